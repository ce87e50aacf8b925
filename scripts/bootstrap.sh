#!/usr/bin/env bash
# Installs what the server and the tests need, outside the checkout, keyed by what is pinned:
#   $DAP_CACHE/ort-<version>-<sha8>/libonnxruntime.so.<version>  (from the PyPI onnxruntime wheel)
#   $DAP_CACHE/venv-<hash of training/requirements.txt>/          (Python virtual environment)
# Both are built once per machine and reused by fresh clones and CI.
# Usage: scripts/bootstrap.sh [ort|venv|all]   (prints `export ...` lines for the paths it made)
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
cache=${DAP_CACHE:-$HOME/.cache/dap}
what=${1:-all}
mkdir -p "$cache"

# The ONNX Runtime shared library, from the pinned wheel, checksum-verified.
# shellcheck source=ort.pin
. "$here/scripts/ort.pin"

ort_dir="$cache/ort-$ORT_VERSION-${ORT_SHA256:0:8}"
ort_lib="$ort_dir/libonnxruntime.so.$ORT_VERSION"

log() { echo "bootstrap: $*" >&2; }

fetch_ort() {
  if [ -f "$ort_lib" ]; then return 0; fi
  local tmp; tmp=$(mktemp -d)
  log "fetching $ORT_WHEEL from PyPI"
  python3 -m pip download --quiet --no-deps --only-binary=:all: \
    --python-version 3.11 --platform manylinux_2_28_x86_64 \
    "onnxruntime==$ORT_VERSION" -d "$tmp" >&2
  local got; got=$(sha256sum "$tmp/$ORT_WHEEL" | cut -d' ' -f1)
  if [ "$got" != "$ORT_SHA256" ]; then
    log "checksum mismatch for $ORT_WHEEL: expected $ORT_SHA256, got $got"; rm -rf "$tmp"; exit 1
  fi
  mkdir -p "$tmp/x"
  python3 - "$tmp/$ORT_WHEEL" "$tmp/x" <<'PY'
import sys, zipfile
with zipfile.ZipFile(sys.argv[1]) as z:
    for n in z.namelist():
        if n.startswith("onnxruntime/capi/libonnxruntime.so"):
            z.extract(n, sys.argv[2])
PY
  mkdir -p "$ort_dir"
  cp "$tmp/x/onnxruntime/capi/libonnxruntime.so.$ORT_VERSION" "$ort_lib.part"
  mv "$ort_lib.part" "$ort_lib"
  rm -rf "$tmp"
  log "ONNX Runtime $ORT_VERSION at $ort_lib"
}

venv_hash=$(sha256sum "$here/training/requirements.txt" | cut -c1-12)
venv_dir="$cache/venv-$venv_hash"

make_venv() {
  if [ -f "$venv_dir/.complete" ]; then return 0; fi
  log "building Python environment $venv_dir (once per machine; torch is large)"
  rm -rf "$venv_dir"
  python3 -m venv "$venv_dir"
  "$venv_dir/bin/pip" install --quiet --upgrade pip >&2
  "$venv_dir/bin/pip" install --quiet --no-cache-dir -r "$here/training/requirements.txt" >&2
  touch "$venv_dir/.complete"
}

case "$what" in
  ort) fetch_ort; echo "export ORT_DYLIB_PATH=$ort_lib" ;;
  venv) make_venv; echo "export DAP_VENV=$venv_dir" ;;
  all) fetch_ort; make_venv; echo "export ORT_DYLIB_PATH=$ort_lib"; echo "export DAP_VENV=$venv_dir" ;;
  *) log "usage: $0 [ort|venv|all]"; exit 2 ;;
esac
