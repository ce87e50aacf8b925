"""The planner graph in fp32 (`graphs.planner`) against its int8 build (`graphs.planner_int8`,
dap_train.export.quantize) of one model directory, in ONNX Runtime on the CPU (--threads
intra-op threads, every graph optimisation, as the server loads them):

- call by call with the caches bound in place as the server binds them: one call of S = M + 1
  positions per row at batches 1, 4 and 32 (`--batches`), the two graphs alternating in blocks
  of consecutive calls, median of the calls (as bench/moe_forms.py), and the largest logit
  difference;
- the batch-1 greedy generate time of each scene's plan (the whole decode loop in Python and
  the part spent in the planner calls), p50 and p90 over --reps rounds, the graphs alternating
  plan by plan (as bench/graph_forms.py), and how many plans come out the same;
- which kernels ONNX Runtime runs: the op types of each session's optimized graph
  (`SessionOptions.optimized_model_filepath`), and the kernel time per op type of --profile-calls
  calls at the largest batch (ONNX Runtime's profiler, caches bound in place).

Prints JSON with both, the ratios int8/fp32 and the CPU's relevant flags.

    python bench/precision_forms.py [--model-dir models/dap-small] [--scenes tests/fixtures/dap-small/parity.json]
"""
import argparse
import collections
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "training"))
from dap_train.config import config_from_manifest, manifest_action_rule  # noqa: E402
from dap_train.data.client_scene import scenes_from_fixture  # noqa: E402
from dap_train.export.quantize import encode_codes  # noqa: E402
from dap_train.model.action_tokens import ActionTokenizer  # noqa: E402
from dap_train.model.decode import OrtBackend, decode  # noqa: E402
from dap_train.model.layout import Layout  # noqa: E402

from bench_util import Timed, cpu_flags, step_feeds  # noqa: E402

KERNELS = ("MatMul", "Gemm", "FusedMatMul", "MatMulIntegerToFloat", "QLinearMatMul", "MatMulInteger",
           "DynamicQuantizeMatMul", "DynamicQuantizeLinear", "QuantizeLinear", "DequantizeLinear")


def options(threads: int, **kw) -> ort.SessionOptions:
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    for k, v in kw.items():
        setattr(so, k, v)
    return so


def bind(sess, f: dict, cache: dict):
    """An IO binding of one call with every present cache output bound to its past input."""
    io = sess.io_binding()
    for k, v in f.items():
        io.bind_cpu_input(k, v)
    for k, v in cache.items():
        val = ort.OrtValue.ortvalue_from_numpy(v.copy())
        io.bind_ortvalue_input(f"past_{k}", val)
        io.bind_ortvalue_output(f"present_{k}", val)
    io.bind_output("logits")
    return io


def calls(paths: dict, cfg, cap: int, batches: list[int], threads: int, reps: int) -> dict:
    sessions = {k: ort.InferenceSession(str(p), options(threads), providers=["CPUExecutionProvider"])
                for k, p in paths.items()}
    rng = np.random.default_rng(0)
    out = {}
    for batch in batches:
        f = step_feeds(cfg, cap, batch, rng)
        shape = (batch, cfg.n_heads, cap, cfg.head_dim)
        cache = {f"{kv}_{i}": rng.standard_normal(shape).astype(np.float32)
                 for i in range(cfg.n_layers) for kv in ("key", "value")}
        bound, logits = {}, {}
        for k, s in sessions.items():
            io = bind(s, f, cache)
            s.run_with_iobinding(io)
            logits[k] = io.copy_outputs_to_cpu()[0]
            bound[k] = (s, io)
        # Blocks of consecutive calls per graph, the graphs alternating block by block.
        times = {k: [] for k in sessions}
        n = reps if batch < 16 else max(6, reps // 2)
        for _ in range(3):
            for k, (s, io) in bound.items():
                for _ in range(max(2, n // 3)):
                    t0 = time.perf_counter()
                    s.run_with_iobinding(io)
                    times[k].append(time.perf_counter() - t0)
        med = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
        out[str(batch)] = {"fp32_ms": round(med["fp32"], 3), "int8_ms": round(med["int8"], 3),
                           "int8_over_fp32": round(med["int8"] / med["fp32"], 3),
                           "max_abs_logit_diff": float(np.abs(logits["fp32"] - logits["int8"]).max())}
    return out


def generate(paths: dict, manifest: dict, model_dir: Path, scenes_path: Path, threads: int, reps: int) -> dict:
    cfg = config_from_manifest(manifest)
    rule = manifest_action_rule(manifest)
    try:
        scenes = scenes_from_fixture(json.loads(scenes_path.read_text()))
    except (OSError, ValueError, KeyError) as e:
        raise SystemExit(f"{scenes_path}: {e}") from e
    lay, tok = Layout(cfg), ActionTokenizer(cfg.actions, cfg.dt_s)
    codes = encode_codes(model_dir, manifest, scenes)
    backends = {k: Timed(OrtBackend(str(p), threads=threads)) for k, p in paths.items()}

    def run(k, i):
        b = backends[k]
        b.seconds, b.calls = 0.0, 0
        t = time.perf_counter()
        d = decode(b, lay, tok, scenes[i:i + 1], codes[i:i + 1], action_rule=rule)[0]
        return time.perf_counter() - t, b.seconds, b.calls, d

    same = 0
    for i in range(len(scenes)):  # warm-up, and the two graphs' plans
        a, b = run("fp32", i)[3], run("int8", i)[3]
        same += bool((a.action_tokens == b.action_tokens).all() and (a.bev_tokens == b.bev_tokens).all())
    gen = {k: [] for k in paths}
    planner = {k: [] for k in paths}
    n_calls = {}
    for _ in range(reps):
        for i in range(len(scenes)):
            for k in paths:
                g, p, n_calls[k], _ = run(k, i)
                gen[k].append(g)
                planner[k].append(p)
    q = lambda xs, p: round(float(np.percentile(np.array(xs) * 1e3, p)), 3)
    res = {k: {"generate_ms": {"p50": q(gen[k], 50), "p90": q(gen[k], 90)},
               "planner_calls_ms": {"p50": q(planner[k], 50), "p90": q(planner[k], 90)},
               "calls_per_plan": n_calls[k], "plans": len(gen[k])} for k in paths}
    ratio = lambda key, p: round(res["int8"][key][p] / res["fp32"][key][p], 3)
    return {"scenes": str(scenes_path.resolve().relative_to(ROOT) if scenes_path.resolve().is_relative_to(ROOT) else scenes_path),
            "n_scenes": len(scenes), "batch": 1, "action_rule": rule, "same_plans": f"{same}/{len(scenes)}", **res,
            "int8_over_fp32": {"generate_p50": ratio("generate_ms", "p50"), "generate_p90": ratio("generate_ms", "p90"),
                               "planner_calls_p50": ratio("planner_calls_ms", "p50"),
                               "planner_calls_p90": ratio("planner_calls_ms", "p90")}}


def kernels(paths: dict, cfg, cap: int, batch: int, threads: int, n_calls: int) -> dict:
    """Op types of each optimized graph, and the kernel time per op type (ms per call) of
    `n_calls` profiled calls at `batch`."""
    out = {}
    rng = np.random.default_rng(1)
    f = step_feeds(cfg, cap, batch, rng)
    shape = (batch, cfg.n_heads, cap, cfg.head_dim)
    cache = {f"{kv}_{i}": rng.standard_normal(shape).astype(np.float32)
             for i in range(cfg.n_layers) for kv in ("key", "value")}
    with tempfile.TemporaryDirectory(prefix="dap-precision-") as tmp:
        for k, p in paths.items():
            opt = Path(tmp) / f"{k}.optimized.onnx"
            ort.InferenceSession(str(p), options(threads, optimized_model_filepath=str(opt)),
                                 providers=["CPUExecutionProvider"])
            ops = collections.Counter(n.op_type for n in onnx.load(str(opt)).graph.node)
            s = ort.InferenceSession(str(p), options(threads, enable_profiling=True,
                                                     profile_file_prefix=str(Path(tmp) / f"{k}.profile")),
                                     providers=["CPUExecutionProvider"])
            io = bind(s, f, cache)
            s.run_with_iobinding(io)  # the first call's kernels are left out below
            t0 = time.perf_counter_ns()
            for _ in range(n_calls):
                s.run_with_iobinding(io)
            wall = time.perf_counter_ns() - t0
            prof = json.loads(Path(s.end_profiling()).read_text())
            runs = sorted(e["ts"] for e in prof if e.get("cat") == "Session" and e.get("name") == "model_run")
            timed_from = runs[1] if len(runs) > 1 else 0  # the runs after the first
            per_op = collections.Counter()
            for e in prof:
                if e.get("cat") == "Node" and e.get("name", "").endswith("_kernel_time") and e["ts"] >= timed_from:
                    per_op[e["args"]["op_name"]] += e["dur"]
            total = sum(per_op.values())
            out[k] = {"optimized_op_counts": {o: ops[o] for o in KERNELS if ops[o]},
                      "optimized_nodes": sum(ops.values()),
                      "profile": {"batch": batch, "calls": n_calls,
                                  "kernel_ms_per_call": round(total / 1e3 / n_calls, 3),
                                  "wall_ms_per_call": round(wall / 1e6 / n_calls, 3),
                                  "top_ops_ms_per_call": {o: round(v / 1e3 / n_calls, 3)
                                                          for o, v in per_op.most_common(10)},
                                  "top_ops_share": {o: round(v / total, 3) for o, v in per_op.most_common(10)}}}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=ROOT / "models/dap-small")
    ap.add_argument("--scenes", type=Path, default=None,
                    help="parity.json (default: tests/fixtures/NAME/parity.json for a model directory NAME "
                         "that has one, such as dap-small and dap-v2, else tests/fixtures/parity.json)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=15, help="calls per graph and batch")
    ap.add_argument("--gen-reps", type=int, default=3, help="rounds over the scenes for the generate time")
    ap.add_argument("--batches", default="1,4,32", help="comma-separated batch sizes")
    ap.add_argument("--profile-calls", type=int, default=5)
    a = ap.parse_args()
    try:
        manifest = json.loads((a.model_dir / "manifest.json").read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"{a.model_dir / 'manifest.json'}: {e}") from e
    g = manifest["graphs"]
    if "planner_int8" not in g:
        raise SystemExit(f"{a.model_dir}: no graphs.planner_int8 (python -m dap_train.export.quantize {a.model_dir})")
    paths = {"fp32": a.model_dir / g["planner"]["file"], "int8": a.model_dir / g["planner_int8"]["file"]}
    cfg = config_from_manifest(manifest)
    cap = manifest["kv_capacity"]
    own = ROOT / "tests/fixtures" / a.model_dir.resolve().name / "parity.json"
    scenes = a.scenes or (own if own.is_file() else ROOT / "tests/fixtures/parity.json")
    batches = [int(b) for b in a.batches.split(",")]
    q = manifest.get("quantization", {})
    out = {"model_dir": str(a.model_dir), "threads": a.threads, "onnxruntime": ort.__version__,
           "python": platform.python_version(), "cpu": cpu_flags(),
           "int8": {k: q.get(k) for k in ("method", "weight_type", "weight_bits", "activation_type", "per_channel",
                                          "fp32_exclusion", "quantized_matmuls")},
           "calls": calls(paths, cfg, cap, batches, a.threads, a.reps),
           "generate": generate(paths, manifest, a.model_dir, scenes, a.threads, a.gen_reps),
           "kernels": kernels(paths, cfg, cap, max(batches), a.threads, a.profile_calls)}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
