#!/usr/bin/env bash
# Serves the shipped default model: fetches the pinned ONNX Runtime library (once per machine),
# builds the release binaries and starts dap-server. Extra arguments go to dap-server, e.g.
#   scripts/serve.sh --addr 127.0.0.1:50051 --model-dir models/dap-fixture   # the small test model instead of the default
set -euo pipefail
cd "$(dirname "$0")/.."
eval "$(scripts/bootstrap.sh ort)"
cargo build --release --locked --bins
exec target/release/dap-server "$@"
