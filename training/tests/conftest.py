import os
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "training"))
torch.set_num_threads(min(2, os.cpu_count() or 1))


@pytest.fixture
def tiny_cfg():
    from dap_train.config import ModelConfig, RasterSpec

    return ModelConfig(name="tiny", raster=RasterSpec(height=32, width=16, ego_row=24, ego_col=8),
                       codebook_size=32, code_dim=8, vq_channels=(8, 8), n_layers=2, n_heads=2,
                       d_model=32, n_experts=4, expert_top_k=2, d_expert=32, horizon_steps=3, history_steps=2)
