"""What the Python benchmarks share: a timed planner backend, one step's planner-call inputs and the
CPU's relevant flags."""
import time
from pathlib import Path

import numpy as np

FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_tile", "amx_int8")


class Timed:
    """A backend whose run() time is summed (every argument, ego_state included, passed on)."""

    def __init__(self, backend):
        self.backend, self.seconds, self.calls = backend, 0.0, 0

    def __getattr__(self, name):
        return getattr(self.backend, name)

    def run(self, *args, **kwargs):
        t = time.perf_counter()
        out = self.backend.run(*args, **kwargs)
        self.seconds += time.perf_counter() - t
        self.calls += 1
        return out


def cpu_flags() -> dict:
    """The CPU's model name and, for each of FLAGS, whether /proc/cpuinfo lists it."""
    flags, model = set(), ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags") and not flags:
                flags = set(line.split(":", 1)[1].split())
            elif line.startswith("model name") and not model:
                model = line.split(":", 1)[1].strip()
    except OSError as e:
        return {"error": f"/proc/cpuinfo: {e}"}
    return {"model": model, **{f: f in flags for f in FLAGS}}


def step_feeds(cfg, cap: int, batch: int, rng) -> dict:
    """The inputs of a call (b)-like step at position 7·(M+1) (every row attends to its past and
    causally; random BEV codes), with the ego's state (one value per feature and row) for a model
    that takes it; the caches are bound separately."""
    s = cfg.bev_tokens + 1
    w = 7 * s
    mask = np.zeros((batch, s, cap), bool)
    mask[:, :, :w] = True
    for r in range(s):
        mask[:, r, w:w + r + 1] = True
    f = {"input_ids": rng.integers(4, 4 + cfg.codebook_size, (batch, s)), "step_ids": np.full((batch, s), 7),
         "slot_ids": np.tile(np.arange(s) % cfg.bev_tokens, (batch, 1)), "type_ids": np.ones((batch, s), np.int64),
         "attention_mask": mask, "write_index": np.full(batch, w), "logit_index": np.arange(0, batch * s, 2)}
    if cfg.ego_features:
        f["ego_state"] = np.ones((batch, len(cfg.ego_features)), np.float32)
    return f
