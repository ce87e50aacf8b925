"""What the Python benchmarks share: a timed planner backend and the CPU's relevant flags."""
import time
from pathlib import Path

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
