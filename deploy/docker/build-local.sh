#!/usr/bin/env bash
# Assembles a service's container image on a machine that reaches no container registry and runs
# no Docker engine (as the project's CI machine): from the binary built here with
# `cargo build --profile deploy`, with buildah (vfs storage, no RUN step), in the layout of the
# Dockerfile's final stage: the binary in /usr/local/bin; the shared libraries it links, copied
# from this machine (what gcr.io/distroless/cc-debian12 provides: glibc, libgcc, libstdc++); CA
# certificates; the nonroot user 65532; /tmp; for the API, onnxruntime's library in
# /usr/lib/squeezepose (where `--engine auto` looks). The Dockerfiles are the reference build;
# this script stands in for them where they cannot run, and measures the result.
#
#   deploy/docker/build-local.sh infer-api [LIBONNXRUNTIME]   # or render-worker, trainer-worker
#
# Prints one JSON line: the image, its size (uncompressed, as `buildah images` counts it) and the
# gzip-compressed size of its one layer (what a registry stores and a node pulls).
set -euo pipefail
# Docker format: OCI images have no HEALTHCHECK.
export BUILDAH_FORMAT=docker
svc=${1:?usage: build-local.sh infer-api|render-worker|trainer-worker [LIBONNXRUNTIME]}
ort=${2:-${ORT_DYLIB_PATH:-}}
target=${CARGO_TARGET_DIR:-target}
bin="$target/deploy/squeezepose-$svc"
[[ -x $bin ]] || { echo "error: $bin is missing: cargo build --profile deploy -p squeezepose-$svc" >&2; exit 1; }
command -v buildah >/dev/null || { echo "error: buildah is missing (apt-get install buildah)" >&2; exit 1; }

root=$(mktemp -d)
trap 'rm -rf "$root"' EXIT
copy_with_libs() { # FILE DEST: the file and every library it links, at their paths
  install -D -m 0755 "$1" "$root$2"
  ldd "$1" | awk '/=> \//{print $3} /^\s*\/lib/{print $1}' | while read -r lib; do
    [[ -e $root$lib ]] || install -D -m 0644 "$(readlink -f "$lib")" "$root$lib"
  done
}
copy_with_libs "$bin" "/usr/local/bin/squeezepose-$svc"
entry=("/usr/local/bin/squeezepose-$svc")
config=(--env TMPDIR=/tmp)
if [[ $svc == infer-api ]]; then
  [[ -f $ort ]] || { echo "error: the API image needs libonnxruntime.so: pass it or set ORT_DYLIB_PATH" >&2; exit 1; }
  copy_with_libs "$ort" /usr/lib/squeezepose/libonnxruntime.so
  config+=(--env SQUEEZEPOSE_LISTEN=0.0.0.0:8080 --env SQUEEZEPOSE_GRPC_LISTEN=0.0.0.0:50051
    --env ORT_DYLIB_PATH=/usr/lib/squeezepose/libonnxruntime.so --port 8080 --port 50051
    --healthcheck "CMD /usr/local/bin/squeezepose-infer-api healthcheck --url http://127.0.0.1:8080/healthz"
    --healthcheck-interval 15s --healthcheck-timeout 5s --healthcheck-start-period 30s)
fi
install -D -m 0644 /etc/ssl/certs/ca-certificates.crt "$root/etc/ssl/certs/ca-certificates.crt"
mkdir -p "$root/etc" "$root/home/nonroot" "$root/tmp"
chmod 1777 "$root/tmp"
printf 'root:x:0:0:root:/root:/sbin/nologin\nnonroot:x:65532:65532:nonroot:/home/nonroot:/sbin/nologin\n' > "$root/etc/passwd"
printf 'root:x:0:\nnonroot:x:65532:\n' > "$root/etc/group"
chown -R 65532:65532 "$root/home/nonroot"

image="localhost/squeezepose/$svc:0.1.0-local"
b=(buildah --storage-driver vfs)
c=$("${b[@]}" from scratch)
"${b[@]}" copy "$c" "$root/" / >/dev/null
"${b[@]}" config --user 65532:65532 --entrypoint "[\"${entry[0]}\"]" "${config[@]}" "$c"
"${b[@]}" commit --quiet --format docker --rm "$c" "$image" >/dev/null
size=$("${b[@]}" images --format '{{.Size}}' "$image" | head -n1)
layer_gz=$(tar -C "$root" -cf - . | gzip -6 | wc -c)
printf '{"image":"%s","size":"%s","layer_gzip_bytes":%s,"binary_bytes":%s}\n' \
  "$image" "$size" "$layer_gz" "$(stat -c %s "$bin")"
