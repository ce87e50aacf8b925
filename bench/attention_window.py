"""The planner graph's attention window on against off, on the same graph (a windowed
planner.onnx, dap_train.export.window): the batch-1 greedy generate of each fixture scene in ONNX
Runtime on the CPU, with the caches bound in place as the server binds them. With the window on,
each call's mask (and so each layer's attention) spans the cache up to the call's last new
position; off, the whole capacity, as a graph without the window is driven. The two alternate
plan by plan; per model and thread count, the median planner-call time per plan over --reps
rounds, the ratio on/off, and how many plans come out bitwise the same (tokens and logits).
Prints JSON with the CPU's relevant flags.

    python bench/attention_window.py [--model-dirs models/dap-small models/dap-v2] [--threads 1 2] [--reps 5]
"""
import argparse
import json
import platform
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "training"))
from dap_train.config import config_from_manifest, manifest_action_rule  # noqa: E402
from dap_train.data.client_scene import scenes_from_fixture  # noqa: E402
from dap_train.export.quantize import encode_codes  # noqa: E402
from dap_train.model.action_tokens import ActionTokenizer  # noqa: E402
from dap_train.model.decode import OrtBackend, decode  # noqa: E402
from dap_train.model.layout import Layout  # noqa: E402

from bench_util import Timed, cpu_flags  # noqa: E402

FIXTURES = {"dap-small": "tests/fixtures/dap-small/parity.json", "dap-v2": "tests/fixtures/dap-v2/parity.json",
            "dap-fixture": "tests/fixtures/parity.json"}


def same(a, b) -> bool:
    return all(np.array_equal(getattr(a, f), getattr(b, f))
               for f in ("bev_tokens", "action_tokens", "bev_logits", "action_logits"))


def measure(model_dir: Path, scenes_path: Path, threads: int, reps: int) -> dict:
    try:
        manifest = json.loads((model_dir / "manifest.json").read_text())
        scenes = scenes_from_fixture(json.loads(scenes_path.read_text()))
    except (OSError, ValueError, KeyError) as e:
        raise SystemExit(f"{model_dir} / {scenes_path}: {e}") from e
    cfg, rule = config_from_manifest(manifest), manifest_action_rule(manifest)
    lay, tok = Layout(cfg), ActionTokenizer(cfg.actions, cfg.dt_s)
    codes = encode_codes(model_dir, manifest, scenes)
    graph = str(model_dir / manifest["graphs"]["planner"]["file"])
    backends = {"on": OrtBackend(graph, threads=threads), "off": OrtBackend(graph, threads=threads)}
    if not backends["on"].kv_window:
        raise SystemExit(f"{graph}: no attention window (python -m dap_train.export.window {model_dir})")
    backends["off"].kv_window = False
    timed = {k: Timed(b) for k, b in backends.items()}

    def plan(k, i):
        timed[k].seconds = 0.0
        d = decode(timed[k], lay, tok, scenes[i:i + 1], codes[i:i + 1], action_rule=rule)[0]
        return timed[k].seconds, d

    n_same = sum(same(plan("on", i)[1], plan("off", i)[1]) for i in range(len(scenes)))  # and warm-up
    times = {k: [] for k in timed}
    for _ in range(reps):
        for i in range(len(scenes)):
            for k in timed:
                times[k].append(plan(k, i)[0])
    med = {k: 1e3 * float(np.median(v)) for k, v in times.items()}
    return {"model_dir": str(model_dir), "threads": threads, "kv_capacity": manifest["kv_capacity"],
            "bev_tokens_per_step": manifest["bev_tokens_per_step"], "plans_per_side": len(times["on"]),
            "planner_ms_per_plan_p50": {k: round(v, 3) for k, v in med.items()},
            "on_over_off": round(med["on"] / med["off"], 3), "bitwise_same_plans": f"{n_same}/{len(scenes)}"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dirs", type=Path, nargs="+", default=[ROOT / "models/dap-small", ROOT / "models/dap-v2"])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--reps", type=int, default=5)
    a = ap.parse_args()
    import onnxruntime

    rows = [measure(d, ROOT / FIXTURES.get(d.resolve().name, "tests/fixtures/dap-v2/parity.json"), t, a.reps)
            for t in a.threads for d in a.model_dirs]
    print(json.dumps({"cpu": cpu_flags(), "machine": platform.machine(), "onnxruntime": onnxruntime.__version__,
                      "runs": rows}, indent=1))


if __name__ == "__main__":
    main()
