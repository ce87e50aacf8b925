"""Op-level profile of the planner graph in ONNX Runtime: a representative decode step at a
given batch (call (a) at step 4 and call (b) at step 4, past lengths as in a real plan).
Prints the share of each op type.   python bench/profile_planner.py --batch 32"""
import argparse
import collections
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import onnxruntime as ort

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "training"))
from dap_train.model.planner import block_mask  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("--batch", type=int, default=32)
ap.add_argument("--model-dir", default=str(ROOT / "models/dap-fixture"))
ap.add_argument("--reps", type=int, default=20)
a = ap.parse_args()
man = json.loads((Path(a.model_dir) / "manifest.json").read_text())
d = man["model"]
L, h, hd, M = d["n_layers"], d["n_heads"], d["head_dim"], man["bev_tokens_per_step"]
so = ort.SessionOptions()
so.intra_op_num_threads = 2
so.enable_profiling = True
so.profile_file_prefix = os.path.join(tempfile.mkdtemp(), "planner")
s = ort.InferenceSession(str(Path(a.model_dir) / "planner.onnx"), so)
B = a.batch
prefix = 1 + man["history_steps"] * (M + 1)
rng = np.random.default_rng(0)
feeds = []
for S, P, n_log, types in ((1 + M, prefix + 3 * (M + 1), M, [2] + [3] * M), (M, prefix + 3 * (M + 1) + 1, 1, [1] * M)):
    t_all = [1] * P + types
    st = [0] * P + [7] * S
    mask = block_mask(t_all, st, P).numpy()
    feeds.append({
        "input_ids": rng.integers(4, 260, (B, S)), "step_ids": np.full((B, S), 7), "slot_ids": np.tile(np.arange(S) % M, (B, 1)),
        "type_ids": np.tile(np.array(types), (B, 1)), "attention_mask": np.broadcast_to(mask, (B, S, P + S)).copy(),
        "past_key": rng.standard_normal((L, B, h, P, hd)).astype(np.float32),
        "past_value": rng.standard_normal((L, B, h, P, hd)).astype(np.float32),
        "logit_index": np.tile(np.arange(S - n_log, S), (B, 1))})
for _ in range(3):
    for f in feeds:
        s.run(None, f)
for _ in range(a.reps):
    for f in feeds:
        s.run(None, f)
prof = json.load(open(s.end_profiling()))
by_op = collections.Counter()
for e in prof:
    if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
        by_op[e["args"]["op_name"]] += e["dur"]
total = sum(by_op.values())
print(f"batch {B}: {total / 1e3 / a.reps:.2f} ms of kernels per (a)+(b) pair")
for op, us in by_op.most_common(12):
    print(f"  {op:24s} {100 * us / total:5.1f}%")
