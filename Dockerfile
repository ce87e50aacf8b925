# syntax=docker/dockerfile:1.7
# DAP planner service image. Stages: the pinned ONNX Runtime library (checksum-verified, from
# PyPI), a cached dependency build, the release build, and a slim non-root runtime.

FROM python:3.11-slim-bookworm AS ort
WORKDIR /src
COPY scripts/bootstrap.sh scripts/ort.pin scripts/
COPY training/requirements.txt training/
RUN DAP_CACHE=/opt/dap scripts/bootstrap.sh ort > /opt/ort.env \
 && cp /opt/dap/ort-*/libonnxruntime.so.* /opt/libonnxruntime.so.1.31.1

FROM rust:1.95-bookworm AS deps
WORKDIR /src
# Dependencies only: a dummy crate with the real manifest and lock file, cached until they change.
COPY Cargo.toml Cargo.lock build.rs rustfmt.toml ./
COPY proto proto
COPY scripts/ort.pin scripts/ort.pin
RUN mkdir -p src/bin \
 && echo 'fn main() {}' > src/bin/dap-server.rs && echo 'fn main() {}' > src/bin/dap-cli.rs \
 && echo '' > src/lib.rs \
 && cargo build --release --locked --bins \
 && rm -rf src target/release/.fingerprint/dap-*

FROM deps AS build
COPY src src
RUN cargo build --release --locked --bins && strip target/release/dap-server target/release/dap-cli

FROM debian:bookworm-slim AS runtime
RUN groupadd --system dap && useradd --system --gid dap --home-dir /srv/dap --shell /usr/sbin/nologin dap \
 && apt-get update && apt-get install -y --no-install-recommends ca-certificates \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /srv/dap
# The server looks for the library beside its binary.
COPY --from=ort /opt/libonnxruntime.so.1.31.1 /usr/local/bin/libonnxruntime.so.1.31.1
COPY --from=build /src/target/release/dap-server /src/target/release/dap-cli /usr/local/bin/
COPY models models
USER dap
ENV DAP_ADDR=0.0.0.0:50051 DAP_METRICS_ADDR=0.0.0.0:9090 DAP_MODEL_DIR=/srv/dap/models/dap-fixture \
    RUST_LOG=info,ort=warn
EXPOSE 50051 9090
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
  CMD ["/usr/local/bin/dap-cli", "health", "--server", "http://127.0.0.1:50051"]
ENTRYPOINT ["/usr/local/bin/dap-server"]
