#!/usr/bin/env bash
# The closed-loop comparison of models/dap-small's card (docs/CLOSED_LOOP.md): highway-env drives
# each row over PlanStream on the closed-loop test seeds, EPISODES per family per row, every row on
# the same seeds: the IDM/MOBIL expert (native, and its own plan tracked), constant velocity,
# constant speed along the lane, BC (the shipped model) with and without post-tuning and on its
# int8 planner graph, and the SAC-BC and traj-only ablations. The per-episode records go to
# models/dap-small/closed_loop/ (a killed run resumes where it stopped), then the card's
# "Closed-loop" section and its figure are made from them.
#   bench/closed_loop.sh [EPISODES]     (default 25; needs target/release/dap-server)
set -euo pipefail
cd "$(dirname "$0")/.."
eval "$(scripts/bootstrap.sh all)"
export ORT_DYLIB_PATH
n=${1:-25}
m=../models/dap-small
cd training
"$DAP_VENV/bin/python" -m dap_train.eval.closed_loop.compare \
  --model dap-small-bc=$m --model dap-small-sac-bc=$m/ablations/sac_bc --model dap-small-traj-only=$m/ablations/traj_only \
  --no-post-tuning-of dap-small-bc --int8-of dap-small-bc --episodes "$n" --workers 2 --out ../out/closed-loop --records $m/closed_loop --resume
"$DAP_VENV/bin/python" -m dap_train.eval.closed_loop.card $m
"$DAP_VENV/bin/python" -m dap_train.eval.closed_loop.render --model-dir $m --records $m/closed_loop/dap-small-bc.jsonl \
  --pick collision --ticks 8 --out ../out/closed-loop/frames --png $m/closed_loop/collision.png
