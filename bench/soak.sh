#!/usr/bin/env bash
# Resident memory under sustained load: dap-server with 8 closed-loop clients for DURATION
# seconds (default 600), RSS sampled every 10 s from /proc. Prints "t_s rss_kib" lines and
# the change of RSS from the 60 s sample to the end.
#   bench/soak.sh [DURATION]
set -euo pipefail
cd "$(dirname "$0")/.."
dur=${1:-600}
eval "$(scripts/bootstrap.sh ort)"
cargo build --release --locked --bins >&2
. bench/serve.sh
dir=$(mktemp -d)
load=""
target/release/dap-server --addr 127.0.0.1:0 --metrics-addr 127.0.0.1:0 --ready-file "$dir/ready.json" \
  > "$dir/server.log" 2>&1 &
pid=$!
trap 'kill $pid $load 2>/dev/null || true; rm -rf "$dir"' EXIT
addr=$(ready_addr "$dir/ready.json" "$pid" "$dir/server.log")
wait_health "$addr" "$dir/server.log"
target/release/dap-cli bench --server "http://$addr" --scenes tests/fixtures/parity.json \
  --requests 100000000 --concurrency 8 --warmup 0 > /dev/null 2>&1 &
load=$!
start=$(date +%s)
while [ $(( $(date +%s) - start )) -lt "$dur" ]; do
  echo "$(( $(date +%s) - start )) $(awk '/VmRSS/ {print $2}' /proc/$pid/status)"
  sleep 10
done | tee /dev/stderr | awk '$1 >= 60 && !b {b = $2} {last = $2} END {if (!b) {print "no sample at 60 s or later (DURATION under 70 s)"; exit}
  printf "RSS at 60 s %d KiB, at end %d KiB: %+.1f%%\n", b, last, 100 * (last - b) / b}'
