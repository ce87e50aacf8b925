import pytest
import torch

from dap_train.config import ModelConfig, paper_scale, planner_parameter_count
from dap_train.planner import Planner, count_parameters
from dap_train.train import scheduled_sampling_p


def test_scheduled_sampling_rises_from_0_to_1():
    ps = [scheduled_sampling_p(i, 11) for i in range(11)]
    assert ps[0] == 0.0 and ps[-1] == 1.0
    assert ps == pytest.approx([i / 10 for i in range(11)])
    assert all(a <= b for a, b in zip(ps, ps[1:]))
    w = [scheduled_sampling_p(i, 11, warmup=0.5) for i in range(11)]
    assert w[:6] == [0.0] * 6 and w[-1] == 1.0 and w[8] == pytest.approx(0.6)
    assert scheduled_sampling_p(5, 11, p_max=0.5) == pytest.approx(0.25)
    assert scheduled_sampling_p(0, 1) == 1.0


def test_paper_scale_has_about_120m_parameters_without_allocating(tiny_cfg):
    cfg = paper_scale()
    cfg.validate()
    with torch.device("meta"):
        pl = Planner(cfg)
    assert all(p.is_meta for p in pl.parameters())
    n = count_parameters(pl)
    assert n == planner_parameter_count(cfg)
    assert 115e6 <= n <= 125e6, n
    for c in (tiny_cfg, ModelConfig()):
        assert planner_parameter_count(c) == count_parameters(Planner(c))
