"""The planner graph's MoE layers, sparse (the shipped form: each token through its top-k
experts only, NonZero/Gather/ScatterND) against dense (every expert on every token, one batched
MatMul, the unrouted weighted 0), built from the same weights, timed call by call in ONNX
Runtime with the caches bound in place as the server binds them: one call of S = M + 1
positions per row at batches 1, 4 and 32 (`--batches`), the two forms alternating in blocks of
consecutive calls, median of the calls.
Prints JSON with both and the ratio dense/sparse, and the largest logit difference.

    python bench/moe_forms.py [--model-dir models/dap-small] [--threads 2]
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "training"))
from dap_train.export.planner_graph import build_planner_graph  # noqa: E402
from dap_train.train.run_files import load_model  # noqa: E402

from bench_util import step_feeds  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model-dir", type=Path, default=ROOT / "models/dap-small")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--batches", default="1,4,32", help="comma-separated batch sizes")
    a = ap.parse_args()
    cfg, _, planner = load_model(a.model_dir)
    cap = planner.kv_capacity()
    so = ort.SessionOptions()
    so.intra_op_num_threads = a.threads
    so.log_severity_level = 3
    sessions = {name: ort.InferenceSession(build_planner_graph(planner, dense_moe=dense).SerializeToString(), so)
                for name, dense in (("sparse", False), ("dense", True))}
    rng = np.random.default_rng(0)
    out = {"model_dir": str(a.model_dir), "threads": a.threads, "onnxruntime": ort.__version__, "batches": {}}
    for batch in (int(b) for b in a.batches.split(",")):
        f = step_feeds(cfg, cap, batch, rng)
        shape = (batch, cfg.n_heads, cap, cfg.head_dim)
        cache = {f"{kv}_{i}": rng.standard_normal(shape).astype(np.float32)
                 for i in range(cfg.n_layers) for kv in ("key", "value")}
        bindings, logits = {}, {}
        for name, s in sessions.items():
            io = s.io_binding()
            for k, v in f.items():
                io.bind_cpu_input(k, v)
            for k, v in cache.items():
                val = ort.OrtValue.ortvalue_from_numpy(v.copy())
                io.bind_ortvalue_input(f"past_{k}", val)
                io.bind_ortvalue_output(f"present_{k}", val)
            io.bind_output("logits")
            s.run_with_iobinding(io)
            logits[name] = io.copy_outputs_to_cpu()[0]
            bindings[name] = (s, io)
        # Blocks of consecutive calls per form, the forms alternating block by block: calls
        # of one form back to back, as a server makes them (alternating call by call, each
        # form's caches evict the other's).
        times = {name: [] for name in sessions}
        reps = a.reps if batch < 16 else max(6, a.reps // 2)
        for _ in range(3):
            for name, (s, io) in bindings.items():
                for _ in range(max(2, reps // 3)):
                    t0 = time.perf_counter()
                    s.run_with_iobinding(io)
                    times[name].append(time.perf_counter() - t0)
        med = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
        out["batches"][str(batch)] = {"sparse_ms": round(med["sparse"], 3), "dense_ms": round(med["dense"], 3),
                                      "dense_over_sparse": round(med["dense"] / med["sparse"], 3),
                                      "max_abs_logit_diff": float(np.abs(logits["sparse"] - logits["dense"]).max())}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
