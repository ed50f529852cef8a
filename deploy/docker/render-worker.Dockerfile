# syntax=docker/dockerfile:1
# squeezepose-render-worker: the render worker: claims render jobs and stores the rendered views. From the repository root:
#
#   docker build -f deploy/docker/render-worker.Dockerfile -t squeezepose/render-worker:0.1.0 .
#
# Runs as 65532 on a read-only root filesystem; it writes only under /tmp (mount an emptyDir):
# the jobs run in sandboxed child processes of the same binary over files in a temporary folder.
ARG RUST_VERSION=1.95

FROM docker.io/library/rust:${RUST_VERSION}-bookworm AS build
WORKDIR /src
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --locked --profile deploy -p squeezepose-render-worker --bin squeezepose-render-worker \
 && install -D target/deploy/squeezepose-render-worker /out/usr/local/bin/squeezepose-render-worker

# glibc and libgcc, CA certificates, a nonroot user; no shell.
FROM gcr.io/distroless/cc-debian12:nonroot
COPY --from=build /out/ /
USER 65532:65532
ENV TMPDIR=/tmp
ENTRYPOINT ["/usr/local/bin/squeezepose-render-worker"]
