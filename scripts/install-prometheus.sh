#!/usr/bin/env bash
# Installs Debian's `prometheus` package (the server and `promtool`, 2.42 on bookworm) once per
# machine, for tests/metrics_prometheus.rs. Does nothing when both are on PATH already. The
# package's own service is not used (the tests start their own server with their own flags).
# Needs root, or sudo without a password, and a Debian or Ubuntu apt.
set -euo pipefail

if command -v prometheus >/dev/null 2>&1 && command -v promtool >/dev/null 2>&1; then
  exit 0
fi
log() { echo "install-prometheus: $*" >&2; }
if ! command -v apt-get >/dev/null 2>&1; then
  log "prometheus/promtool missing and no apt-get: install Prometheus 2.x so that both are on PATH"
  exit 1
fi
sudo=()
if [ "$(id -u)" -ne 0 ]; then
  if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
    sudo=(sudo -n)
  else
    log "prometheus/promtool missing: run as root, or: apt-get install -y prometheus"
    exit 1
  fi
fi
install() {
  "${sudo[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends prometheus >&2
}
log "installing Debian's prometheus package"
if ! install; then
  log "retrying after apt-get update"
  "${sudo[@]}" apt-get update -q >&2
  install
fi
command -v promtool >/dev/null 2>&1 || { log "promtool still not on PATH"; exit 1; }
log "$(prometheus --version 2>&1 | head -1)"
