# syntax=docker/dockerfile:1.7
# DAP planner service image. Stages: the pinned ONNX Runtime library (checksum-verified, from
# PyPI, by scripts/bootstrap.sh against scripts/ort.pin), a cached dependency build, the release
# build, and a slim non-root runtime with no build tools. deploy/image-check.sh performs the same
# steps without a Docker engine and checks the result (run by scripts/test.sh).

FROM python:3.11-slim-bookworm AS ort
WORKDIR /src
COPY scripts/bootstrap.sh scripts/ort.pin scripts/
COPY training/requirements.txt training/
# bootstrap.sh downloads the pinned wheel, refuses it unless its sha256 matches ort.pin, and
# extracts the library; the version in the file name below must match ORT_VERSION in ort.pin.
RUN DAP_CACHE=/opt/dap scripts/bootstrap.sh ort \
 && cp /opt/dap/ort-*/libonnxruntime.so.1.31.1 /opt/libonnxruntime.so.1.31.1

FROM rust:1.95-bookworm AS deps
WORKDIR /src
# Dependencies only: a dummy crate with the real manifest, lock file and build script, cached
# until one of them changes.
COPY Cargo.toml Cargo.lock build.rs ./
COPY proto proto
COPY scripts/ort.pin scripts/ort.pin
RUN mkdir -p src/bin \
 && echo 'fn main() {}' > src/bin/dap-server.rs && echo 'fn main() {}' > src/bin/dap-cli.rs \
 && touch src/lib.rs \
 && cargo build --release --locked --bins \
 && rm -rf src target/release/.fingerprint/dap-* target/release/deps/dap* target/release/deps/libdap*

FROM deps AS build
COPY src src
RUN cargo build --release --locked --bins \
 && strip target/release/dap-server target/release/dap-cli

FROM debian:bookworm-slim AS runtime
# A numeric user, so that Kubernetes' runAsNonRoot can verify it without /etc/passwd.
RUN groupadd --system --gid 10001 dap \
 && useradd --system --uid 10001 --gid 10001 --home-dir /srv/dap --shell /usr/sbin/nologin dap
WORKDIR /srv/dap
# The server looks for the library beside its binary (no ORT_DYLIB_PATH needed).
COPY --from=ort /opt/libonnxruntime.so.1.31.1 /usr/local/bin/libonnxruntime.so.1.31.1
COPY --from=build /src/target/release/dap-server /src/target/release/dap-cli /usr/local/bin/
COPY models/dap-small /srv/dap/models/dap-small
COPY deploy/dap.toml /etc/dap/dap.toml
USER 10001:10001
# The image's configuration file (listen on all interfaces, the shipped model); Kubernetes mounts
# its ConfigMap over /etc/dap. DAP_* variables override the file, flags override both.
ENV DAP_CONFIG=/etc/dap/dap.toml RUST_LOG=info,ort=warn
EXPOSE 50051 9090
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
  CMD ["/usr/local/bin/dap-cli", "health", "--server", "http://127.0.0.1:50051"]
ENTRYPOINT ["/usr/local/bin/dap-server"]
