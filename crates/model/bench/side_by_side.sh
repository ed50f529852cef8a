#!/usr/bin/env bash
# Side-by-side latency of squeezepose's engines and preprocessing against the anchors, in one run:
#   squeezepose bench infer (tract, ort)  vs  ../shared/bench/ort_bench.py   (same ONNX file)
#   squeezepose bench preprocess          vs  opencv_preprocess.py (IMREAD_REDUCED_COLOR_8 + resize)
# Usage: eval "$(/work/shared/bench/setup.sh)"; BIN=target/release/squeezepose crates/model/bench/side_by_side.sh IMAGE.jpg...
# Prints one JSON line per measurement. Rounds are interleaved (ROUNDS, default 2) so that machine
# noise hits all contenders alike; compare ratios within a round. PREPROCESS_ONLY=1 skips the engines;
# CORE (default 0) is the core the single-thread preprocessing runs pinned to.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
BIN=${BIN:-target/release/squeezepose}
BENCH_DIR=${BENCH_DIR:-$here/../../../../shared/bench}
ROUNDS=${ROUNDS:-2}
ITERS=${ITERS:-50}
PREPROCESS_ONLY=${PREPROCESS_ONLY:-0}
CORE=${CORE:-0}
: "${BENCH_PY:?run eval \"\$(/work/shared/bench/setup.sh)\" first}"
tmp=$(mktemp -d)
model=$tmp/squeezeposenet-224.onnx
# BIN is the CLI, or this crate's `bench` example (same measurements, smaller build).
example=false; [[ $(basename "$BIN") == bench ]] && example=true
infer() { # ENGINE THREADS
  if $example; then "$BIN" infer "$model" "$1" "$2" 1 "$ITERS"
  else "$BIN" bench infer --model "$model" --engine "$1" --threads "$2" --iters "$ITERS" 2>/dev/null | tail -1; fi
}
prep() { # IMAGE
  if $example; then taskset -c "$CORE" "$BIN" preprocess "$1"
  else taskset -c "$CORE" "$BIN" bench preprocess "$1" 2>/dev/null | tail -1; fi
}
if [[ $PREPROCESS_ONLY != 1 ]]; then
  if $example; then "$BIN" init "$model"; else "$BIN" model init --out "$model" --seed 1 >/dev/null; fi
  ort_lib=${ORT_DYLIB_PATH:-$("$BENCH_PY" -c 'import onnxruntime, os, glob; print(sorted(glob.glob(os.path.join(os.path.dirname(onnxruntime.__file__), "capi", "libonnxruntime.so*")))[-1])')}
fi
for round in $(seq "$ROUNDS"); do
  [[ $PREPROCESS_ONLY == 1 ]] && echo "{\"round\":$round}"
  for t in 1 2; do
    [[ $PREPROCESS_ONLY == 1 ]] && break
    echo "{\"round\":$round,\"threads\":$t}"
    infer tract "$t"
    ORT_DYLIB_PATH=$ort_lib infer ort "$t"
    "$BENCH_PY" "$BENCH_DIR/ort_bench.py" "$model" --threads "$t" --iters "$ITERS"
  done
  for img in "$@"; do
    prep "$img"
    taskset -c "$CORE" "$BENCH_PY" "$here/opencv_preprocess.py" "$img"
  done
done
rm -rf "$tmp"
