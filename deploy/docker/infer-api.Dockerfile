# syntax=docker/dockerfile:1
# squeezepose-infer-api: the HTTP and gRPC API, with onnxruntime's shared library so that
# `--engine auto` (the default) runs on onnxruntime. From the repository root:
#
#   docker build -f deploy/docker/infer-api.Dockerfile -t squeezepose/infer-api:0.1.0 .
#
# The same image runs the migration Job: `squeezepose-infer-api migrate`.
# Runs as 65532 on a read-only root filesystem; it writes only under /tmp (mount an emptyDir).
ARG RUST_VERSION=1.95
ARG ORT_VERSION=1.32.0

FROM docker.io/library/rust:${RUST_VERSION}-bookworm AS build
WORKDIR /src
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --locked --profile deploy -p squeezepose-infer-api --bin squeezepose-infer-api \
 && install -D target/deploy/squeezepose-infer-api /out/usr/local/bin/squeezepose-infer-api

# The library out of the onnxruntime wheel (PyPI), where `--engine auto` looks for it.
FROM docker.io/library/python:3.11-slim-bookworm AS onnxruntime
ARG ORT_VERSION
RUN pip download --no-deps --only-binary=:all: "onnxruntime==${ORT_VERSION}" -d /wheel \
 && python -m zipfile -e /wheel/onnxruntime-*.whl /wheel/x \
 && install -D /wheel/x/onnxruntime/capi/libonnxruntime.so.* /out/usr/lib/squeezepose/libonnxruntime.so

# glibc, libgcc and libstdc++ (onnxruntime needs it), CA certificates, a nonroot user; no shell.
FROM gcr.io/distroless/cc-debian12:nonroot
COPY --from=build /out/ /
COPY --from=onnxruntime /out/ /
USER 65532:65532
ENV SQUEEZEPOSE_LISTEN=0.0.0.0:8080 \
    SQUEEZEPOSE_GRPC_LISTEN=0.0.0.0:50051 \
    ORT_DYLIB_PATH=/usr/lib/squeezepose/libonnxruntime.so \
    TMPDIR=/tmp
EXPOSE 8080 50051
HEALTHCHECK --interval=15s --timeout=5s --start-period=30s \
  CMD ["/usr/local/bin/squeezepose-infer-api", "healthcheck", "--url", "http://127.0.0.1:8080/healthz"]
ENTRYPOINT ["/usr/local/bin/squeezepose-infer-api"]
