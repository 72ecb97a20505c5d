# The `legnav` binary in a small runtime image. Build from the repository root:
#   docker build -f deploy/container/Dockerfile -t legnav:dev .
# GPU variant for the learner (see docs/cluster.md): a CUDA runtime base and the learner's GPU
# backend feature, once it exists (issue 4; burn's `cuda` feature needs a CUDA toolkit and an
# LLVM download at build time, so that image is built on a machine that has both):
#   docker build -f deploy/container/Dockerfile \
#     --build-arg RUNTIME_IMAGE=nvidia/cuda:12.6.3-runtime-ubuntu24.04 \
#     --build-arg CARGO_FEATURES=cuda -t legnav:cuda .
ARG RUNTIME_IMAGE=debian:bookworm-slim

FROM rust:1.95-bookworm AS build
# iceoryx2's bindings are generated with libclang at build time; protox compiles the .proto
# files in pure Rust, so no protoc is needed.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libclang-dev \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
ARG CARGO_FEATURES=""
RUN cargo build --release --locked -p legnav ${CARGO_FEATURES:+--features "$CARGO_FEATURES"} \
 && cp target/release/legnav /usr/local/bin/legnav

FROM ${RUNTIME_IMAGE}
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --uid 10001 --create-home legnav
COPY --from=build /usr/local/bin/legnav /usr/local/bin/legnav
USER 10001
# gRPC (learner 50051, orchestrator 50052); /metrics, /healthz, /readyz (9100, 9200, 9300).
EXPOSE 50051 50052 9100 9200 9300
ENTRYPOINT ["/usr/local/bin/legnav"]
CMD ["--help"]
