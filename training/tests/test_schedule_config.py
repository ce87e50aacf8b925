import pytest
import torch

from dap_train.config import ModelConfig, paper_scale, planner_parameter_count
from dap_train.model.planner import Planner, count_parameters
from dap_train.train.bc import scheduled_sampling_p


def test_scheduled_sampling_rises_from_0_to_1():
    ps = [scheduled_sampling_p(i, 11) for i in range(11)]
    assert ps[0] == 0.0 and ps[-1] == 1.0
    assert ps == pytest.approx([i / 10 for i in range(11)])
    assert all(a <= b for a, b in zip(ps, ps[1:]))
    w = [scheduled_sampling_p(i, 11, warmup=0.5) for i in range(11)]
    assert w[:6] == [0.0] * 6 and w[-1] == 1.0 and w[8] == pytest.approx(0.6)
    assert scheduled_sampling_p(5, 11, p_max=0.5) == pytest.approx(0.25)
    assert scheduled_sampling_p(0, 1) == 0.0


def test_scheduled_sampling_can_reach_1_early_and_stay_there():
    f = [scheduled_sampling_p(i, 11, warmup=0.2, full=0.5) for i in range(11)]
    assert f[:3] == [0.0] * 3 and f[3] == pytest.approx(1 / 3) and f[4] == pytest.approx(2 / 3)
    assert f[5:] == [1.0] * 6
    # full = 1 is the plain ramp
    assert [scheduled_sampling_p(i, 11, warmup=0.5, full=1.0) for i in range(11)] == \
        [scheduled_sampling_p(i, 11, warmup=0.5) for i in range(11)]
    for warmup, full in ((0.5, 0.5), (0.6, 0.4), (-0.1, 0.5), (0.0, 1.5)):
        with pytest.raises(ValueError, match="warmup < full"):
            scheduled_sampling_p(3, 11, warmup=warmup, full=full)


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


def test_sequence_batch_takes_future_rasters_as_bev_targets(tiny_cfg):
    import numpy as np

    from dap_train.data.synthetic import make_scene
    from dap_train.model.vqvae import VQVAE
    from dap_train.train.bc import SequenceBatch, _encode_frames

    torch.manual_seed(0)
    cfg = tiny_cfg
    samples = [make_scene(cfg, i) for i in range(3)]
    scenes, futs = [s for s, _ in samples], [m["future"] for _, m in samples]
    r = cfg.raster
    rasters = np.random.default_rng(0).choice([0, 255], (3, cfg.horizon_steps, r.num_channels, r.height, r.width)).astype(np.uint8)
    vq = VQVAE(cfg).eval()
    sb = SequenceBatch(cfg, vq, scenes, futs, future_rasters=rasters, rewards=np.ones((3, cfg.horizon_steps)))
    want = torch.from_numpy(_encode_frames(vq, rasters))
    assert torch.equal(sb.future_codes, want)
    got = (sb.ids[:, sb.v_target_pos] - sb.vocab.bev_start).view(3, cfg.horizon_steps, -1)
    assert torch.equal(got, want)
    assert sb.rewards.shape == (3, cfg.horizon_steps)
    plain = SequenceBatch(cfg, vq, scenes, futs)
    assert plain.future_codes is None and plain.rewards is None
    assert torch.equal(plain.actions, sb.actions)


def test_paper_preset_trains_the_paper_scale_model():
    from dataclasses import replace

    from dap_train.train.pipeline import PRESETS

    cfg = replace(ModelConfig(), **PRESETS["paper"].model)
    cfg.validate()
    assert planner_parameter_count(cfg) == planner_parameter_count(paper_scale())
    assert PRESETS["paper"].bc_lr == 1e-4
