"""Op-level profile of the planner graph (form 2) in ONNX Runtime: the two calls of a
representative decode step at a given batch, call (a) [A, Q x M] and call (b) [V x M, PAD] of
step 4, each S = M + 1 positions per row, with the caches bound in place as the server binds
them. Prints the time per (a)+(b) pair and the share of each op type.

    python bench/profile_planner.py --batch 32 [--model-dir models/dap-small] [--threads 2]
"""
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
from dap_train.config import config_from_manifest  # noqa: E402
from dap_train.model.layout import Layout  # noqa: E402
from dap_train.model.planner import capacity_mask  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("--batch", type=int, default=32)
ap.add_argument("--model-dir", default=str(ROOT / "models/dap-small"))
ap.add_argument("--reps", type=int, default=20)
ap.add_argument("--threads", type=int, default=2)
ap.add_argument("--step", type=int, default=4, help="the future step whose two calls are profiled")
a = ap.parse_args()
md = Path(a.model_dir)
man = json.loads((md / "manifest.json").read_text())
if man.get("schema_version") != 2:
    raise SystemExit(f"{md / 'manifest.json'}: schema_version {man.get('schema_version')}; this profiles form 2")
lay = Layout(config_from_manifest(man))
L, h, hd = man["model"]["n_layers"], man["model"]["n_heads"], man["model"]["head_dim"]
M, S, CAP, B = lay.M, lay.width, man["kv_capacity"], a.batch
so = ort.SessionOptions()
so.intra_op_num_threads = a.threads
so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
so.enable_profiling = True
so.profile_file_prefix = os.path.join(tempfile.mkdtemp(), "planner")
sess = ort.InferenceSession(str(md / man["graphs"]["planner"]["file"]), so, providers=["CPUExecutionProvider"])
rng = np.random.default_rng(0)
w = lay.step_write_index(a.step)
calls = []
for rows, wi, logit_pos in ((lay.action(a.step - 1, 0) + lay.query_block(a.step), w, range(1, M + 1)),
                            (lay.bev_block(a.step, rng.integers(0, lay.vocab.n_codes, M).tolist()) + lay.pad(a.step),
                             w + 1, [M - 1])):
    mask = capacity_mask(rows.types, rows.steps, wi, CAP, pad=[i == lay.vocab.pad_id for i in rows.ids]).numpy()
    t = lambda f: np.tile(np.array(getattr(rows, f), np.int64), (B, 1))
    calls.append({"input_ids": t("ids"), "step_ids": t("steps"), "slot_ids": t("slots"), "type_ids": t("types"),
                  "attention_mask": np.broadcast_to(mask, (B, S, CAP)).copy(), "write_index": np.full(B, wi, np.int64),
                  "logit_index": (np.arange(B)[:, None] * S + np.array(list(logit_pos))[None]).reshape(-1)})
    if "ego_state" in man["graphs"]["planner"]["inputs"]:  # a model that takes the ego's state
        calls[-1]["ego_state"] = np.ones((B, len(man["ego_state"]["features"])), np.float32)
cache = [ort.OrtValue.ortvalue_from_numpy(rng.standard_normal((B, h, CAP, hd)).astype(np.float32))
         for _ in range(2 * L)]


def run(feeds):
    io = sess.io_binding()
    for k, v in feeds.items():
        io.bind_cpu_input(k, v)
    io.bind_output("logits")
    for i in range(L):
        for j, kv in enumerate(("key", "value")):
            io.bind_ortvalue_input(f"past_{kv}_{i}", cache[2 * i + j])
            io.bind_ortvalue_output(f"present_{kv}_{i}", cache[2 * i + j])
    sess.run_with_iobinding(io)


for _ in range(3):
    for f in calls:
        run(f)
for _ in range(a.reps):
    for f in calls:
        run(f)
prof = json.load(open(sess.end_profiling()))
by_op = collections.Counter()
for e in prof:
    if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
        by_op[e["args"]["op_name"]] += e["dur"]
total = sum(by_op.values())
print(f"batch {B}, S = {S}, CAP = {CAP}, {a.threads} threads: {total / 1e3 / (a.reps + 3):.2f} ms of kernels "
      f"per (a)+(b) pair")
for op, us in by_op.most_common(12):
    print(f"  {op:24s} {100 * us / total:5.1f}%")
