import os
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "training"))
# dap_client from this checkout (clients/python): the shared environment holds no copy of it
# (dap_train.eval.closed_loop.planners.dap_client says why).
sys.path.insert(0, str(ROOT / "clients" / "python"))
torch.set_num_threads(min(2, os.cpu_count() or 1))


@pytest.fixture
def tiny_cfg():
    from dap_train.config import ModelConfig, RasterSpec

    return ModelConfig(name="tiny", raster=RasterSpec(height=32, width=16, ego_row=24, ego_col=8),
                       codebook_size=32, code_dim=8, vq_channels=(8, 8), n_layers=2, n_heads=2,
                       d_model=32, n_experts=4, expert_top_k=2, d_expert=32, horizon_steps=3, history_steps=2)


@pytest.fixture(scope="session")
def server_bin(tmp_path_factory):
    """The dap-server binary of this checkout, built by cargo now (incremental; CARGO_TARGET_DIR
    honoured) and copied out of the target directory, so that a later build into a shared one
    does not change it under the session's tests."""
    import json
    import shutil
    import subprocess

    if shutil.which("cargo") is None:
        pytest.skip("cargo is not on PATH: the dap-server binary cannot be built")
    r = subprocess.run(["cargo", "build", "--release", "--locked", "--bin", "dap-server", "--message-format=json"],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-4000:]
    exes = [m["executable"] for m in map(json.loads, filter(None, r.stdout.splitlines()))
            if m.get("reason") == "compiler-artifact" and m.get("target", {}).get("name") == "dap-server"
            and m.get("executable")]
    assert exes, "cargo built no dap-server executable"
    return Path(shutil.copy2(exes[-1], tmp_path_factory.mktemp("bin") / "dap-server"))
