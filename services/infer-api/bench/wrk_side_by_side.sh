#!/usr/bin/env bash
# Side-by-side service throughput, in one run: `squeezepose serve` against ../shared/bench/ref_service.py
# (FastAPI + onnxruntime + OpenCV, 2 uvicorn workers) on the same 224×224 model file, each loaded with
# `wrk -t2 -c8 -d${DUR}s --latency` on POST …/localize, for every JPEG given.
# Usage (from the repository root, after `cargo build --release`):
#   eval "$(bash ../shared/bench/setup.sh)"
#   services/infer-api/bench/wrk_side_by_side.sh [--engine ort|tract|auto] IMAGE.jpg...
# Test photos: $BENCH_PY crates/model/bench/make_photo.py p640.jpg --size 640x480 (and 4000x2250).
# Needs wrk (Debian package `wrk`) and curl. Prints requests/s and p50/p99 per contender and image.
set -euo pipefail
root=$(cd "$(dirname "$0")/../../.." && pwd)
BIN=${BIN:-$root/target/release/squeezepose}
[[ -x $BIN ]] || BIN=${CARGO_TARGET_DIR:-$root/target}/release/squeezepose
BENCH_DIR=${BENCH_DIR:-$root/../shared/bench}
DUR=${DUR:-10}
PORT=${PORT:-18181}
REF_PORT=${REF_PORT:-8099}
: "${BENCH_VENV:?run eval \"\$(bash ../shared/bench/setup.sh)\" first}"
engine=ort
if [[ ${1:-} == --engine ]]; then engine=$2; shift 2; fi
(($# > 0)) || { echo "usage: $0 [--engine E] IMAGE.jpg..." >&2; exit 2; }
images=()
for img in "$@"; do images+=("$(cd "$(dirname "$img")" && pwd)/$(basename "$img")"); done
if [[ -z ${ORT_DYLIB_PATH:-} ]]; then
  ORT_DYLIB_PATH=$(find "$BENCH_VENV" -name 'libonnxruntime.so*' -type f | head -n1)
  export ORT_DYLIB_PATH
fi
tmp=$(mktemp -d)
pids=()
cleanup() { kill "${pids[@]}" 2>/dev/null || true; wait 2>/dev/null || true; rm -rf "$tmp"; }
trap cleanup EXIT
"$BIN" model init --out "$tmp/m224.onnx" >/dev/null

"$BIN" serve --database-url "sqlite://$tmp/db.sqlite" --storage "file://$tmp/blobs" \
  --listen "127.0.0.1:$PORT" --grpc-listen "127.0.0.1:$((PORT + 1))" --workers none \
  --publish "bench=$tmp/m224.onnx" --engine "$engine" >"$tmp/serve.log" 2>&1 &
pids+=($!)
(cd "$BENCH_DIR" && SPN_MODEL="$tmp/m224.onnx" exec "$BENCH_VENV/bin/uvicorn" ref_service:app \
  --workers 2 --port "$REF_PORT" >"$tmp/ref.log" 2>&1) &
pids+=($!)
for _ in $(seq 120); do
  curl -sf "127.0.0.1:$PORT/readyz" >/dev/null && grep -q 'admin key: ' "$tmp/serve.log" && break
  sleep 0.5
done
key=$(grep -o 'admin key: [^ ]*' "$tmp/serve.log" | head -n1 | cut -d' ' -f3)
[[ -n $key ]] || { cat "$tmp/serve.log" >&2; echo "serve did not start" >&2; exit 1; }
for _ in $(seq 120); do
  curl -s -o /dev/null -X POST --data-binary "@${images[0]}" "127.0.0.1:$REF_PORT/localize" && break
  sleep 0.5
done
cat >"$tmp/ours.lua" <<LUA
wrk.method = "POST"
wrk.headers["Content-Type"] = "image/jpeg"
wrk.headers["Authorization"] = "Bearer $key"
local f = assert(io.open(os.getenv("WRK_BODY"), "rb")); wrk.body = f:read("*all"); f:close()
LUA
for img in "${images[@]}"; do
  for who in serve ref_service; do
    if [[ $who == serve ]]; then
      url=http://127.0.0.1:$PORT/v1/environments/bench/localize script=$tmp/ours.lua
    else
      url=http://127.0.0.1:$REF_PORT/localize script=$BENCH_DIR/post.lua
    fi
    WRK_BODY=$img wrk -t2 -c8 -d3s -s "$script" "$url" >/dev/null 2>&1 # warm-up
    out=$(WRK_BODY=$img wrk -t2 -c8 -d"${DUR}s" --latency -s "$script" "$url")
    rps=$(awk '/Requests\/sec/ {print $2}' <<<"$out")
    p50=$(awk '$1 == "50%" {print $2}' <<<"$out")
    p99=$(awk '$1 == "99%" {print $2}' <<<"$out")
    bad=$(awk '/Non-2xx/ {print $NF}' <<<"$out")
    printf '%-12s %-8s %s  req/s %8s  p50 %9s  p99 %9s  non-2xx %s\n' \
      "$who" "($engine)" "$(basename "$img")" "$rps" "$p50" "$p99" "${bad:-0}"
  done
done
