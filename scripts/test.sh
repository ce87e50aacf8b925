#!/usr/bin/env bash
# Runs every test: the Rust unit and integration tests (the real server binary over gRPC on
# loopback, a real Prometheus scraping it) and the Python training/export tests. Installs what
# they need once per machine (scripts/bootstrap.sh, scripts/install-prometheus.sh), outside the
# checkout.
set -euo pipefail
cd "$(dirname "$0")/.."
# Disk: a cold run needs about 1 GiB for target/ and, where the virtual environment is not yet
# built, about 6 GiB for it (torch's PyPI wheel brings the CUDA libraries). Say so up front rather
# than let a build die half-way with "No space left on device".
avail_mib=$(( $(df -Pk . | awk 'NR == 2 { print $4 }') / 1024 ))
if [ "$avail_mib" -lt 2048 ]; then
    echo "warning: only $avail_mib MiB free on the checkout's file system; target/ needs about 1 GiB and a new virtual environment about 6 GiB (under ~/.cache/dap)" >&2
fi
eval "$(scripts/bootstrap.sh all)"
export ORT_DYLIB_PATH DAP_VENV
# A real Prometheus and promtool for tests/metrics_prometheus.rs (Debian's package, once).
scripts/install-prometheus.sh

echo "== Rust: cargo fmt --check (rustfmt.toml)"
if cargo fmt --version >/dev/null 2>&1; then
    cargo fmt --check
else
    echo "rustfmt is not installed with this toolchain: formatting not checked (rustup component add rustfmt)"
fi

echo "== Rust: the fault-injection server (tests/fault_injection.rs), in its own target dir so that target/release/dap-server stays feature-free"
CARGO_TARGET_DIR=target/faults cargo build --release --locked --features fault-injection --bin dap-server
echo "== Rust: the library's unit tests with fault injection compiled in (src/engine/fault.rs)"
CARGO_TARGET_DIR=target/faults cargo test --release --locked --features fault-injection --lib
export DAP_FAULT_SERVER="$PWD/target/faults/release/dap-server" DAP_REQUIRE_FAULT_TESTS=1

echo "== Rust: cargo test --release"
cargo test --release --locked

echo "== Deploy: the image build without Docker (deploy/image-check.sh), the Kubernetes manifests (deploy/k8s-check.sh)"
deploy/image-check.sh
deploy/k8s-check.sh

echo "== Python: pytest training/tests"
(cd training && "$DAP_VENV/bin/python" -m pytest -q -p no:cacheprovider tests)
