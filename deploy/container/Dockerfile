# The `legnav` binary in a small runtime image. Build from the repository root:
#   docker build -f deploy/container/Dockerfile -t legnav:dev .
# GPU variant for the learner (docs/cluster.md): the `cuda` feature (burn's LibTorch backend
# with the CUDA device) links libtorch from the PyPI torch==2.11.0 wheel, which also carries the
# CUDA libraries, so the runtime base only needs the driver (the NVIDIA container toolkit):
#   docker build -f deploy/container/Dockerfile \
#     --build-arg RUNTIME_IMAGE=nvidia/cuda:13.0.0-base-ubuntu24.04 \
#     --build-arg CARGO_FEATURES=cuda -t legnav:cuda .
# Run the learner there with `--device cuda:0`.
ARG RUNTIME_IMAGE=debian:bookworm-slim

FROM rust:1.95-bookworm AS build
# iceoryx2's bindings are generated with libclang at build time; protox compiles the .proto
# files in pure Rust, so no protoc is needed.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libclang-dev python3-venv \
 && rm -rf /var/lib/apt/lists/*
ARG CARGO_FEATURES=""
# Only the LibTorch builds (`tch`, `cuda`) need torch; /opt/torch stays empty otherwise.
RUN mkdir -p /opt/torch \
 && case ",${CARGO_FEATURES}," in \
      *,tch,*|*,cuda,*) python3 -m venv /opt/torch && /opt/torch/bin/pip install --no-cache-dir torch==2.11.0 ;; \
    esac
# torch-sys finds libtorch through this python; the binary records its lib dir as rpath.
ENV LIBTORCH_USE_PYTORCH=1 LIBTORCH_BYPASS_VERSION_CHECK=1 PATH=/opt/torch/bin:$PATH
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p legnav ${CARGO_FEATURES:+--features "$CARGO_FEATURES"} \
 && cp target/release/legnav /usr/local/bin/legnav

FROM ${RUNTIME_IMAGE}
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --uid 10001 --create-home legnav
# libtorch and its CUDA libraries, at the path the binary's rpath names (empty without torch).
COPY --from=build /opt/torch /opt/torch
COPY --from=build /usr/local/bin/legnav /usr/local/bin/legnav
USER 10001
# gRPC (learner 50051, orchestrator 50052); /metrics, /healthz, /readyz (9100, 9200, 9300).
EXPOSE 50051 50052 9100 9200 9300
ENTRYPOINT ["/usr/local/bin/legnav"]
CMD ["--help"]
