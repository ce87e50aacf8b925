"""Stage I's training loop: multi-step scheduled sampling is the planner's own rollout, a stopped
run resumes to the same weights, and the learning curve records train and val losses."""
import dataclasses

import numpy as np
import pytest
import torch

from dap_train.data.synthetic import make_scene
from dap_train.model.action_tokens import ActionTokenizer
from dap_train.model.decode import TorchBackend, decode, encode_scene_codes
from dap_train.model.layout import Layout
from dap_train.model.planner import Planner
from dap_train.model.vqvae import VQVAE
from dap_train.train.bc import (SequenceBatch, bc_terms, BCWeights, drop_history_actions, history_action_positions,
                                sampled_inputs, train_planner)


def _setup(cfg, n=6, seed=0):
    torch.manual_seed(seed)
    vq, pl = VQVAE(cfg).eval(), Planner(cfg).eval()
    with torch.no_grad():  # weights larger than the initialisation's, so that predictions vary
        for w in pl.parameters():
            w.add_(torch.randn_like(w) * 0.1)
    made = [make_scene(cfg, 100 + i) for i in range(n)]
    sb = SequenceBatch(cfg, vq, [s for s, _ in made], [m["future"] for _, m in made])
    return vq, pl, sb, [s for s, _ in made]


@pytest.mark.parametrize("ego", [(), ("speed",)], ids=["plain", "ego_state"])
def test_2t_passes_at_p1_are_the_free_running_rollout(tiny_cfg, ego):
    cfg = dataclasses.replace(tiny_cfg, ego_features=ego, action_decode="argmax")
    vq, pl, sb, scenes = _setup(cfg)
    lay, tok = Layout(cfg), ActionTokenizer(cfg.actions, cfg.dt_s)
    idx = torch.arange(len(sb))
    g = torch.Generator().manual_seed(0)
    ids = sampled_inputs(pl, sb, idx, 1.0, 1.0, g, passes=2 * cfg.horizon_steps)
    dec = decode(TorchBackend(pl), lay, tok, scenes, encode_scene_codes(vq, scenes), action_rule="argmax")
    voc = sb.vocab
    for b, d in enumerate(dec):
        got_v = (ids[b, sb.v_target_pos] - voc.bev_start).numpy().reshape(cfg.horizon_steps, -1)
        got_a = (ids[b, sb.a_target_pos] - voc.action_start).numpy()
        assert np.array_equal(got_v, d.bev_tokens) and np.array_equal(got_a, d.action_tokens), b
    # One pass is not the rollout: its later steps are predicted from the logged earlier ones.
    one = sampled_inputs(pl, sb, idx, 1.0, 1.0, torch.Generator().manual_seed(0), passes=1)
    assert not torch.equal(one, ids)


def test_history_dropout_hides_only_the_past_actions_of_the_drawn_rows(tiny_cfg):
    cfg = dataclasses.replace(tiny_cfg, ego_features=("speed",))
    _, pl, sb, _ = _setup(cfg, n=64)
    lay = Layout(cfg)
    hist = history_action_positions(sb)
    # The prefix [CMD, V, A, …, V, A] holds one action token per history step, each after its V block.
    assert hist.tolist() == [(k + 1) * (lay.M + 1) for k in range(cfg.history_steps)]
    ids = drop_history_actions(sb, sb.ids.clone(), 0.5, torch.Generator().manual_seed(3))
    changed = (ids != sb.ids)
    rows = changed.any(1)
    assert 10 < int(rows.sum()) < 54  # about half of 64 rows
    # A drawn row loses every history action and nothing else; the others are untouched.
    assert bool((ids[rows][:, hist] == sb.vocab.pad_id).all())
    keep = torch.ones(ids.shape[1], dtype=torch.bool)
    keep[hist] = False
    assert torch.equal(ids[:, keep], sb.ids[:, keep]) and torch.equal(ids[~rows], sb.ids[~rows])
    assert torch.equal(drop_history_actions(sb, sb.ids.clone(), 0.0, torch.Generator()), sb.ids)
    # The loss sees the hidden history: with every row's past hidden it differs from the logged one's.
    idx = torch.arange(8)
    with torch.no_grad():
        a, _ = bc_terms(pl, sb, idx, BCWeights(), 0.0, torch.Generator().manual_seed(0))
        b, _ = bc_terms(pl, sb, idx, BCWeights(), 0.0, torch.Generator().manual_seed(0), history_dropout=1.0)
    assert float(a) != float(b)


def test_a_stopped_stage1_resumes_to_the_same_weights_and_curve(tiny_cfg, tmp_path):
    cfg = dataclasses.replace(tiny_cfg, ego_features=("speed",))
    _, pl0, sb, _ = _setup(cfg)
    init = {k: v.clone() for k, v in pl0.state_dict().items()}
    kw = dict(steps=8, batch=3, seed=4, ss_warmup=0.2, ss_full=0.6, val=sb, curve_every=2, ss_passes=2,
              log=lambda m: None)
    whole = Planner(cfg)
    whole.load_state_dict(init)
    curve_whole: list = []
    train_planner(whole, sb, curve=curve_whole, **kw)
    assert [p["step"] for p in curve_whole] == [2, 4, 6, 8]
    assert all({"traj", "bev"} <= set(p["train"]) and {"traj", "bev"} <= set(p["val"]) for p in curve_whole)

    path = tmp_path / "stage1.pt"
    part = Planner(cfg)
    part.load_state_dict(init)

    class Stop(Exception):
        pass

    def stop_after_save(m):
        if "curve" in m and "'step': 6" in m:
            raise Stop

    with pytest.raises(Stop):
        train_planner(part, sb, curve=[], resume_path=path, save_every=2, **{**kw, "log": stop_after_save})
    resumed = Planner(cfg)
    resumed.load_state_dict(init)  # a fresh process: the weights come from the file
    curve: list = []
    train_planner(resumed, sb, curve=curve, resume_path=path, save_every=2, **kw)
    for k, v in whole.state_dict().items():
        assert torch.equal(v, resumed.state_dict()[k]), k
    assert curve == curve_whole


def test_a_stage1_loss_on_a_cuda_device_keeps_every_tensor_there(tiny_cfg):
    """The CUDA path of Stage I without a GPU: the loss of a batch (two chained scheduled-sampling
    passes at p = 1, then the teacher-forced pass) with the planner and the sequences on a fake
    CUDA device (FakeTensorMode: shapes and devices, no data). A tensor made on the CPU inside it
    (a cache, a mask, a random draw) would fail it with a device mismatch."""
    from torch._subclasses.fake_tensor import FakeTensorMode
    from torch.fx.experimental.symbolic_shapes import ShapeEnv

    cfg = dataclasses.replace(tiny_cfg, ego_features=("speed",))
    _, pl, sb, _ = _setup(cfg)
    pl.train()
    g = torch.Generator().manual_seed(0)
    # The MoE dispatch's routed rows have a data-dependent count: the shape environment gives it a symbol.
    with FakeTensorMode(allow_non_fake_inputs=True, shape_env=ShapeEnv()):
        pl.to("cuda")
        on_gpu = sb.to("cuda")
        idx = torch.randint(0, len(sb), (4,), generator=g).to("cuda")
        loss, terms = bc_terms(pl, on_gpu, idx, BCWeights(), 1.0, g, passes=2)
    assert loss.device.type == "cuda" and all(t.device.type == "cuda" for t in terms.values())
    assert sb.ids.device.type == "cpu", "SequenceBatch.to moved the original"
    assert {k for k, v in vars(on_gpu).items() if isinstance(v, torch.Tensor) and v.device.type != "cuda"} == set()


def test_the_training_device_is_checked_before_training():
    from dap_train.train.bc import training_device

    assert training_device("cpu") == torch.device("cpu")
    assert training_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    for bad in ("tpu", "gpu", "mps"):
        with pytest.raises(ValueError, match=f"device '{bad}': expected cpu, cuda, cuda:N or auto"):
            training_device(bad)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="sees no CUDA GPU"):
            training_device("cuda:0")
