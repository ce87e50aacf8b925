#!/usr/bin/env bash
# The closed-loop comparison of models/dap-small's card: highway-env drives each planner over
# PlanStream on the held-out closed-loop seeds (docs/CLOSED_LOOP.md), EPISODES per family per row:
# the IDM/MOBIL expert, constant velocity, the traj-only ablation, BC (the shipped model), the
# SAC-BC ablation, and BC without post-tuning. Writes out/closed-loop/<label>/ and
# out/closed-loop/table.md.
#   bench/closed_loop.sh [EPISODES]     (default 8; needs target/release/dap-server)
set -euo pipefail
cd "$(dirname "$0")/.."
eval "$(scripts/bootstrap.sh all)"
export ORT_DYLIB_PATH
n=${1:-8}
out=../out/closed-loop
cd training
run() { "$DAP_VENV/bin/python" -m dap_train.eval.closed_loop.harness --episodes "$n" --workers 2 --out "$out" --quiet "$@"; }
run --planner expert
run --planner cv
m=../models/dap-small
run --planner dap --model-dir $m/ablations/traj_only --label dap-small-traj-only
run --planner dap --model-dir $m --label dap-small-bc
run --planner dap --model-dir $m/ablations/sac_bc --label dap-small-sac-bc
run --planner dap --model-dir $m --label dap-small-bc-no-post-tuning --skip-post-tuning
"$DAP_VENV/bin/python" -m dap_train.eval.closed_loop.table $out/{expert,constant-velocity,dap-small-traj-only,dap-small-bc,dap-small-sac-bc,dap-small-bc-no-post-tuning} > $out/table.md
cat $out/table.md
