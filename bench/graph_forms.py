"""The planner graph's two forms side by side, from the same checkpoint: form 1 (manifest schema 1:
torch.onnx export, the cache concatenated call by call, dense MoE, exactly 2T calls per plan;
dap_train.export.legacy_form) and form 2 (schema 2: built with onnx.helper, fused Attention over
a fixed-capacity cache written in place by TensorScatter, sparse MoE, H + 2T calls of S = M + 1;
dap_train.export.planner_graph). Both are exported into a temporary folder and run in ONNX
Runtime (CPU, --threads intra-op threads, all graph optimisations) on the same scenes, one
request at a time (batch 1): the greedy generate time of each scene's plan (the whole decode
loop in Python, and the part spent in the planner calls), p50 and p90 over --reps rounds, the
two forms alternating plan by plan. The encoder is left out (the same graph for both).
Prints JSON with both forms, the ratio new/old, and the CPU's relevant flags.

    python bench/graph_forms.py [--model-dir models/dap-fixture] [--scenes tests/fixtures/parity.json]
"""
import argparse
import contextlib
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "training"))
from dap_train.config import manifest_action_rule  # noqa: E402
from dap_train.data.client_scene import scenes_from_fixture  # noqa: E402
from dap_train.export import legacy_form  # noqa: E402
from dap_train.export.planner_graph import save_planner_graph  # noqa: E402
from dap_train.model.action_tokens import ActionTokenizer  # noqa: E402
from dap_train.model.decode import OrtBackend, decode, encode_scene_codes  # noqa: E402
from dap_train.model.layout import Layout  # noqa: E402
from dap_train.train.run_files import load_model  # noqa: E402

from bench_util import Timed, cpu_flags  # noqa: E402


def measure(runs: dict, n_scenes: int, reps: int) -> dict:
    """p50/p90 (ms) of each form's generate time and of its planner-call part, per scene plan.
    The forms alternate plan by plan, so that a load on the machine falls on both alike."""
    gen = {k: [] for k in runs}
    planner = {k: [] for k in runs}
    calls = {}
    for _ in range(reps):
        for i in range(n_scenes):
            for k, run_one in runs.items():
                t = time.perf_counter()
                p_s, calls[k] = run_one(i)
                gen[k].append(time.perf_counter() - t)
                planner[k].append(p_s)
    q = lambda xs, p: round(float(np.percentile(np.array(xs) * 1e3, p)), 3)
    return {k: {"generate_ms": {"p50": q(gen[k], 50), "p90": q(gen[k], 90)},
                "planner_calls_ms": {"p50": q(planner[k], 50), "p90": q(planner[k], 90)},
                "calls_per_plan": calls[k], "plans": len(gen[k])} for k in runs}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", type=Path, default=ROOT / "models/dap-fixture", help="holds checkpoint.pt")
    ap.add_argument("--scenes", type=Path, default=ROOT / "tests/fixtures/parity.json")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=5)
    a = ap.parse_args()
    import onnxruntime as ort

    cfg, vq, planner = load_model(a.model_dir)
    try:
        rule = manifest_action_rule(json.loads((a.model_dir / "manifest.json").read_text()))
    except (OSError, ValueError) as e:
        raise SystemExit(f"{a.model_dir / 'manifest.json'}: {e}") from e
    try:
        fx = json.loads(a.scenes.read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"{a.scenes}: {e}") from e
    scenes = scenes_from_fixture(fx)
    lay, tok = Layout(cfg), ActionTokenizer(cfg.actions, cfg.dt_s)
    codes = encode_scene_codes(vq, scenes)
    with tempfile.TemporaryDirectory(prefix="dap-forms-") as tmp:
        old_path, new_path = Path(tmp) / "planner_form1.onnx", Path(tmp) / "planner_form2.onnx"
        # The exporter prints its progress on stdout: keep stdout for the JSON result.
        with contextlib.redirect_stdout(sys.stderr):
            legacy_form.export_planner(planner, old_path)
        save_planner_graph(planner, new_path)
        old = Timed(legacy_form.LegacyOrtBackend(str(old_path), threads=a.threads))
        new = Timed(OrtBackend(str(new_path), threads=a.threads))

        def one(backend, fn):
            def run(i):
                backend.seconds, backend.calls = 0.0, 0
                out = fn(backend, lay, tok, scenes[i:i + 1], codes[i:i + 1], action_rule=rule)
                return backend.seconds, backend.calls, out
            return run

        run_old, run_new = one(old, legacy_form.legacy_decode), one(new, decode)
        # Warm-up, and the two forms' tokens on these scenes.
        same = 0
        for i in range(len(scenes)):
            o, n = run_old(i)[2][0], run_new(i)[2][0]
            same += bool((o.action_tokens == n.action_tokens).all() and (o.bev_tokens == n.bev_tokens).all())
        res = measure({"form1": lambda i: run_old(i)[:2], "form2": lambda i: run_new(i)[:2]}, len(scenes), a.reps)
        res_old, res_new = res["form1"], res["form2"]
        sizes = {"form1_bytes": old_path.stat().st_size, "form2_bytes": new_path.stat().st_size}
    ratio = lambda k, p: round(res_new[k][p] / res_old[k][p], 3)
    print(json.dumps({
        "model_dir": str(a.model_dir), "scenes": str(a.scenes), "n_scenes": len(scenes), "batch": 1,
        "action_rule": rule, "threads": a.threads, "onnxruntime": ort.__version__, "python": platform.python_version(),
        "cpu": cpu_flags(), "same_tokens": f"{same}/{len(scenes)}", **sizes,
        "form1": res_old, "form2": res_new,
        "ratio_new_over_old": {"generate_p50": ratio("generate_ms", "p50"), "generate_p90": ratio("generate_ms", "p90"),
                               "planner_calls_p50": ratio("planner_calls_ms", "p50"),
                               "planner_calls_p90": ratio("planner_calls_ms", "p90")},
    }, indent=1))


if __name__ == "__main__":
    main()
