#!/usr/bin/env bash
# Batch-1 Plan latency of two model directories, side by side in one run: one dap-server per
# model (both up for the whole run), then ROUNDS interleaved rounds of `dap-cli bench --requests
# REQUESTS --concurrency CONCURRENCY` (100 and 1 by default) on the same scene list, A then B.
# Prints each round's client p50 and plans/s, the medians over rounds, the p50 ratio B / A, and
# the CPU's flags; the JSON goes to OUT_DIR. A model
# given as DIR:PRECISION is served at that precision (fp32 or int8, the server's `precision`).
# ENV_A and ENV_B are extra server config overrides (space-separated DAP_KEY=VALUE) for A and B.
#   bench/models_side_by_side.sh [MODEL_A] [MODEL_B] [OUT_DIR]
#   ENV_A="DAP_POST_TUNE__LEAD_GUARD=false DAP_POST_TUNE__ROAD_GUARD=false" \
#     bench/models_side_by_side.sh models/dap-small models/dap-small   # the guards' cost
#   bench/models_side_by_side.sh models/dap-small models/dap-v2:int8
#   ENV_A=DAP_SCHEDULER__ATTENTION_WINDOW=false bench/models_side_by_side.sh models/dap-v2 models/dap-v2   # the window's gain
#   CONCURRENCY=32 REQUESTS=320 bench/models_side_by_side.sh ...   # throughput under 32 closed-loop clients
# SERVER_A and SERVER_B are the dap-server binaries (default target/release/dap-server), e.g. one
# built from an earlier commit with that commit's model directory (the engine of that day):
#   git worktree add --detach ../old COMMIT && (cd ../old && cargo build --release --locked --bins)
#   SERVER_A=../old/target/release/dap-server bench/models_side_by_side.sh ../old/models/dap-small models/dap-v2
# A binary without --ready-file gets ports picked just before it starts (the only ports picked in
# advance here).
#   (defaults models/dap-small models/dap-v2 bench/out-models; ROUNDS=5, SCENES=tests/fixtures/dap-v2/parity.json)
set -euo pipefail
cd "$(dirname "$0")/.."
a=${1:-models/dap-small}
b=${2:-models/dap-v2}
out=${3:-bench/out-models}
rounds=${ROUNDS:-5}
requests=${REQUESTS:-100}
concurrency=${CONCURRENCY:-1}
scenes=${SCENES:-tests/fixtures/dap-v2/parity.json}
mkdir -p "$out"
eval "$(scripts/bootstrap.sh all)"
cargo build --release --locked --bins >&2
. bench/serve.sh
cli=target/release/dap-cli
pids=()
addrs=()
bins=()
trap 'kill "${pids[@]}" 2>/dev/null || true' EXIT
i=0
for m in "$a" "$b"; do
  dir=${m%%:*}
  prec=fp32
  [ "$dir" = "$m" ] || prec=${m#*:}
  extra=${ENV_A:-}
  [ "$i" = 0 ] || extra=${ENV_B:-}
  bin=${SERVER_A:-target/release/dap-server}
  [ "$i" = 0 ] || bin=${SERVER_B:-target/release/dap-server}
  bins+=("$bin")
  ready="$out/ready-$i.json"
  log="$out/server-$i.log"
  rm -f "$ready"
  if "$bin" --help 2>/dev/null | grep -q -- --ready-file; then
    # Port 0: the kernel picks free ports, and the server writes them to its ready file.
    # shellcheck disable=SC2086  # word splitting of the assignments is intended
    env $extra DAP_PRECISION=$prec "$bin" --addr 127.0.0.1:0 --metrics-addr 127.0.0.1:0 \
      --ready-file "$ready" --model-dir "$dir" > "$log" 2>&1 &
    pids+=($!)
    addr=$(ready_addr "$ready" "$!" "$log") || { echo "$m: no server" >&2; exit 1; }
  else
    read -r port mport < <(free_ports)
    addr="127.0.0.1:$port"
    # shellcheck disable=SC2086
    env $extra DAP_PRECISION=$prec "$bin" --addr "$addr" --metrics-addr "127.0.0.1:$mport" \
      --model-dir "$dir" > "$log" 2>&1 &
    pids+=($!)
  fi
  wait_health "$addr" "$log" || { echo "$m: no server" >&2; exit 1; }
  addrs+=("$addr")
  i=$((i + 1))
done
for r in $(seq "$rounds"); do
  for i in 0 1; do
    "$cli" bench --server "http://${addrs[$i]}" --scenes "$scenes" --requests "$requests" --concurrency "$concurrency" \
      --warmup 10 --json "$out/round$r-$i.json" > /dev/null
  done
done
"$DAP_VENV/bin/python" - "$a" "$b" "$out" "$rounds" "$scenes" "${ENV_A:-}" "${ENV_B:-}" "$requests" "$concurrency" \
  "${bins[0]}" "${bins[1]}" <<'PY'
import json, re, statistics, subprocess, sys
from pathlib import Path
a, b, out, rounds, scenes = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5]
env_a, env_b, requests, concurrency = sys.argv[6], sys.argv[7], int(sys.argv[8]), int(sys.argv[9])


def commit(path):
    """The commit of the checkout a binary or model directory lies in (its work tree's HEAD)."""
    r = subprocess.run(["git", "-C", str(Path(path).resolve().parent), "rev-parse", "--short", "HEAD"],
                       capture_output=True, text=True)
    return r.stdout.strip() if r.returncode == 0 else None


servers = [{"binary": p, "commit": commit(p)} for p in sys.argv[10:12]]
info = open("/proc/cpuinfo").read()
flags = set(info.split("flags")[1].split("\n")[0].replace(":", " ").split())
model = re.search(r"model name\s*:\s*(.*)", info)
p50 = {i: [json.load(open(f"{out}/round{r}-{i}.json"))["latency_ms"]["p50"] for r in range(1, rounds + 1)] for i in (0, 1)}
med = {i: statistics.median(v) for i, v in p50.items()}
tput = {i: [json.load(open(f"{out}/round{r}-{i}.json"))["plans_per_s"] for r in range(1, rounds + 1)] for i in (0, 1)}
res = {"cpu": model.group(1) if model else "", "flags": sorted(flags & {"avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_tile"}),
       "scenes": scenes, "rounds": rounds, "requests": requests, "concurrency": concurrency, "models": [a, b],
       "model_commits": [commit(m.split(":")[0] + "/manifest.json") for m in (a, b)],
       "servers": servers, "server_env": [env_a, env_b], "p50_ms_by_round": [p50[0], p50[1]],
       "median_p50_ms": [med[0], med[1]], "ratio_b_over_a": med[1] / med[0],
       "plans_per_s_by_round": [tput[0], tput[1]],
       "median_plans_per_s": [statistics.median(tput[0]), statistics.median(tput[1])]}
# Each round's B / A (the two ran back to back, so that a drift of the machine's speed over the
# run cancels): their median with an interval, and in how many rounds B was the faster.
sys.path.insert(0, "bench")
from pool_rounds import pooled  # noqa: E402
res["by_round"] = {k: v for k, v in pooled([res]).items() if k not in ("models", "runs")}
json.dump(res, open(f"{out}/summary.json", "w"), indent=1)
print(json.dumps(res, indent=1))
PY
