"""Peer (a): the PyTorch reference's own generate loop, eager on CPU, batch 1, on the fixture
scenes: encode with the VQ-VAE, then the reference decode loop (H prefill calls and two calls
per step into the fixed-capacity KV cache) on Planner.forward_capacity."""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "training"))
from dap_train.data.client_scene import scenes_from_fixture  # noqa: E402
from dap_train.export.fixtures import load_checkpoint  # noqa: E402
from dap_train.model.action_tokens import ActionTokenizer  # noqa: E402
from dap_train.model.decode import TorchBackend, decode, encode_scene_codes  # noqa: E402
from dap_train.model.layout import Layout  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("--model-dir", default=str(ROOT / "models/dap-fixture"))
ap.add_argument("--threads", type=int, default=2)
ap.add_argument("--plans", type=int, default=30)
a = ap.parse_args()
torch.set_num_threads(a.threads)
cfg, vq, pl = load_checkpoint(Path(a.model_dir))
scenes = scenes_from_fixture(json.loads((ROOT / "tests/fixtures/parity.json").read_text()))
lay, tok = Layout(cfg), ActionTokenizer(cfg.actions, cfg.dt_s)
backend = TorchBackend(pl)
times = []
for i in range(a.plans + 3):
    s = [scenes[i % len(scenes)]]
    t = time.perf_counter()
    with torch.no_grad():
        codes = encode_scene_codes(vq, s)
        decode(backend, lay, tok, s, codes)
    if i >= 3:
        times.append(time.perf_counter() - t)
print(json.dumps({"plans": a.plans, "threads": a.threads, "p50_ms": float(np.median(times) * 1e3),
                  "p90_ms": float(np.percentile(times, 90) * 1e3)}))
