#!/usr/bin/env bash
# Checks deploy/k8s/ offline (run by scripts/test.sh):
#   - every manifest, and the Secret templates in deploy/k8s/examples/, validates strictly
#     (unknown fields refused) with kubernetes-validate, pinned in deploy/requirements.txt, against
#     its bundled schemas; with no network where the machine allows it (unshare -rn), to prove no
#     schema is fetched;
#   - deploy/k8s-check.py: the Deployment passes --config at the path where it mounts the
#     ConfigMap; `dap-server --print-config` accepts the configuration the container would run
#     with (the ConfigMap's dap.toml, its args, its DAP_* variables); TLS and the bearer token are
#     on, from read-only Secret mounts; the clients' Service carries no metrics port; a
#     NetworkPolicy admits only labelled clients to gRPC and only Prometheus to metrics, and no
#     egress but DNS; no Secret value or PEM private key is committed; the pods are hardened.
# DAP_SERVER_BIN=PATH uses that dap-server, built from this checkout, instead of building
# target/release/dap-server.
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
cd "$here"
fail() { echo "k8s-check: FAIL: $*" >&2; exit 1; }
tools=$(deploy/tools.sh)
k8s_version=1.33.0
offline=()
if unshare -rn true 2>/dev/null; then offline=(unshare -rn); fi
manifests=(deploy/k8s/*.yaml deploy/k8s/examples/*.yaml)
"${offline[@]}" "$tools/kubernetes-validate" --strict --quiet -k "$k8s_version" "${manifests[@]}" \
  || fail "kubernetes-validate"
echo "k8s-check: ${#manifests[@]} manifests valid for Kubernetes $k8s_version (strict${offline:+, offline})"

server=${DAP_SERVER_BIN:-}
if [ -z "$server" ]; then
  cargo build --release --locked --quiet --bin dap-server
  server=target/release/dap-server
fi
"$tools/python" deploy/k8s-check.py "$server" || fail "deploy/k8s/ is not secure by default (above)"
echo "k8s-check: OK"
