#!/usr/bin/env bash
# Fuzzes each target of fuzz/ (cargo-fuzz, libFuzzer, nightly) for a fixed time and prints
# one line per target: executions, executions per second, corpus size, coverage, crashes.
# The working corpus grows in fuzz/corpus/<target>/ (not committed), seeded from the committed
# fuzz/corpus-regression/<target>/; a crash is saved under fuzz/artifacts/<target>/ and makes
# the script exit non-zero. Copy a fixed crash input into fuzz/corpus-regression/<target>/ so
# that tests/fuzz_regression.rs replays it in every test run.
#   bench/fuzz.sh [SECONDS_PER_TARGET] [TARGET...]      (default 60 s, every target)
# Needs: rustup's nightly toolchain and `cargo install cargo-fuzz --locked`.
set -euo pipefail
cd "$(dirname "$0")/.."
secs=${1:-60}
shift || true
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(plan_request action_tokens post_tune scene_file stream_tick codec observations engine_input)
out=bench/out-fuzz
mkdir -p "$out"
# Build every target once (address sanitizer, debug assertions on: overflow panics count).
cargo +nightly fuzz build --debug-assertions >&2
status=0
row() { printf "%-14s %12s %10s %8s %8s %6s\n" "$@" | tee -a "$out/summary.txt"; }
: > "$out/summary.txt"
row target execs execs/s corpus cov crash
for t in "${targets[@]}"; do
  mkdir -p "fuzz/corpus/$t"
  log="$out/$t.log"
  # -rss_limit_mb/-malloc_limit_mb: a runaway allocation is a crash, not a slow death.
  if ! cargo +nightly fuzz run --debug-assertions "$t" "fuzz/corpus/$t" "fuzz/corpus-regression/$t" -- \
      -max_total_time="$secs" -print_final_stats=1 -rss_limit_mb=2048 -malloc_limit_mb=512 -timeout=10 \
      > "$log" 2>&1; then
    status=1
  fi
  execs=$(awk '/stat::number_of_executed_units/ {print $2}' "$log" | tail -1)
  rate=$(awk '/stat::average_exec_per_sec/ {print $2}' "$log" | tail -1)
  cov=$(grep -oE 'cov: [0-9]+' "$log" | tail -1 | awk '{print $2}')
  corpus=$(find "fuzz/corpus/$t" -type f | wc -l)
  crash=$(find "fuzz/artifacts/$t" -type f 2>/dev/null | wc -l)
  row "$t" "${execs:-?}" "${rate:-?}" "$corpus" "${cov:-?}" "$crash"
done
exit $status
