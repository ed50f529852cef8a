# syntax=docker/dockerfile:1
# squeezepose-trainer-worker: the trainer worker: claims train, evaluate and retrain jobs. From the repository root:
#
#   docker build -f deploy/docker/trainer-worker.Dockerfile -t squeezepose/trainer-worker:0.1.0 .
#
# The GPU variant (`squeezepose/trainer-worker:0.1.0-cuda`, for nodes with an NVIDIA GPU) builds
# candle with CUDA on NVIDIA's CUDA images:
#
#   docker build -f deploy/docker/trainer-worker.Dockerfile --build-arg FEATURES=cuda \
#     --build-arg BUILD_IMAGE=docker.io/nvidia/cuda:12.6.3-devel-ubuntu24.04 \
#     --build-arg RUNTIME_IMAGE=docker.io/nvidia/cuda:12.6.3-runtime-ubuntu24.04 \
#     -t squeezepose/trainer-worker:0.1.0-cuda .
#
# (the CUDA build image needs a Rust toolchain: the build stage installs one when cargo is missing).
#
# Runs as 65532 on a read-only root filesystem; it writes only under /tmp (mount an emptyDir):
# the jobs run in sandboxed child processes of the same binary over files in a temporary folder.
ARG RUST_VERSION=1.95
ARG BUILD_IMAGE=docker.io/library/rust:${RUST_VERSION}-bookworm
ARG RUNTIME_IMAGE=gcr.io/distroless/cc-debian12:nonroot

FROM ${BUILD_IMAGE} AS build
ARG FEATURES=""
WORKDIR /src
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    if ! command -v cargo >/dev/null; then \
      apt-get update && apt-get install -y --no-install-recommends curl ca-certificates build-essential \
      && curl -sSf https://sh.rustup.rs | sh -s -- -y --profile minimal; fi \
 && PATH=$HOME/.cargo/bin:$PATH cargo build --locked --profile deploy -p squeezepose-trainer-worker \
      --bin squeezepose-trainer-worker ${FEATURES:+--features $FEATURES} \
 && install -D target/deploy/squeezepose-trainer-worker /out/usr/local/bin/squeezepose-trainer-worker

FROM ${RUNTIME_IMAGE}
COPY --from=build /out/ /
USER 65532:65532
ENV TMPDIR=/tmp
ENTRYPOINT ["/usr/local/bin/squeezepose-trainer-worker"]
