#!/usr/bin/env bash
# Checks deploy/k8s/ offline (run by scripts/test.sh):
#   - every manifest validates strictly (unknown fields refused) with kubernetes-validate, pinned
#     in deploy/requirements.txt, against its bundled schemas; with no network where the machine
#     allows it (unshare -rn), to prove no schema is fetched;
#   - the ConfigMap's dap.toml is accepted by `dap-server --print-config` (keys and values);
#   - the Deployment passes --config at the path where it mounts that ConfigMap.
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
cd "$here"
fail() { echo "k8s-check: FAIL: $*" >&2; exit 1; }
tools=$(deploy/tools.sh)
k8s_version=1.33.0
offline=()
if unshare -rn true 2>/dev/null; then offline=(unshare -rn); fi
"${offline[@]}" "$tools/kubernetes-validate" --strict --quiet -k "$k8s_version" deploy/k8s/*.yaml \
  || fail "kubernetes-validate"
echo "k8s-check: $(ls deploy/k8s/*.yaml | wc -l) manifests valid for Kubernetes $k8s_version (strict${offline:+, offline})"

tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
"$tools/python" - deploy/k8s "$tmp" <<'PY'
import glob, sys, yaml
out = sys.argv[2]
docs = [d for f in sorted(glob.glob(sys.argv[1] + "/*.yaml")) for d in yaml.safe_load_all(open(f)) if d]
cm = next(d for d in docs if d["kind"] == "ConfigMap" and d["metadata"]["name"] == "dap-planner-config")
open(out + "/dap.toml", "w").write(cm["data"]["dap.toml"])
dep = next(d for d in docs if d["kind"] == "Deployment")
pod = dep["spec"]["template"]["spec"]
vol = next(v for v in pod["volumes"] if v.get("configMap", {}).get("name") == "dap-planner-config")
c = pod["containers"][0]
mount = next(m for m in c["volumeMounts"] if m["name"] == vol["name"])
args = c["args"]
want = mount["mountPath"].rstrip("/") + "/dap.toml"
if args[args.index("--config") + 1] != want:
    sys.exit(f"Deployment passes --config {args[args.index('--config') + 1]}, the ConfigMap is mounted as {want}")
PY
cargo build --release --locked --quiet --bin dap-server
target/release/dap-server --config "$tmp/dap.toml" --print-config >/dev/null || fail "the ConfigMap's dap.toml is refused"
echo "k8s-check: the ConfigMap's dap.toml is a valid configuration; OK"
