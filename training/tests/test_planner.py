import pytest
import numpy as np
import torch

from dap_train.data.synthetic import make_scene
from dap_train.model.action_tokens import ActionTokenizer
from dap_train.model.decode import TorchBackend, decode, encode_scene_codes, full_sequence
from dap_train.model.layout import Layout
from dap_train.model.moe import SparseMoE
from dap_train.model.planner import Planner, block_mask
from dap_train.model.vocab import TYPE_ACTION, TYPE_BEV, TYPE_COMMAND, TYPE_QUERY
from dap_train.model.vqvae import VQVAE


def test_block_mask_rules():
    # [C, V, V, A | Q, Q | V, V, A]: history step 0, future step 1.
    types = [TYPE_COMMAND, TYPE_BEV, TYPE_BEV, TYPE_ACTION, TYPE_QUERY, TYPE_QUERY, TYPE_BEV, TYPE_BEV, TYPE_ACTION]
    steps = [0, 0, 0, 0, 1, 1, 1, 1, 1]
    m = block_mask(types, steps)
    assert m[1, 2] and m[2, 1], "a V block is bidirectional"
    assert not m[0, 1], "causal elsewhere"
    assert m[4, :4].all() and m[4, 5] and m[5, 4], "Q sees the past and its own block"
    assert not m[4, 6:].any(), "Q does not see what comes after"
    assert not m[6:, 4:6].any(), "no real token sees a query"
    assert m[8, :4].all() and m[8, 6:].all()


def test_moe_routes_to_top_k():
    moe = SparseMoE(16, 32, n_experts=4, top_k=2)
    x = torch.randn(2, 5, 16)
    probs = torch.softmax(moe.router(x), -1)
    top_w, top_i = probs.topk(2, -1)
    gates = torch.zeros_like(probs).scatter(-1, top_i, top_w / top_w.sum(-1, keepdim=True))
    want = sum(gates[..., e:e + 1] * moe.experts[e](x) for e in range(4))
    assert torch.allclose(moe(x), want, atol=1e-6)
    moe.train()
    moe(x)
    assert torch.isfinite(moe.aux_loss) and moe.aux_loss > 0


@pytest.mark.parametrize("ego", [(), ("speed",)], ids=["plain", "ego_state"])
def test_cached_decode_equals_a_full_sequence_forward(tiny_cfg, ego):
    """The 2T incremental calls with the KV cache give the logits of one full training-shaped pass."""
    import dataclasses

    from dap_train.config import ego_state_values

    torch.manual_seed(0)
    cfg = dataclasses.replace(tiny_cfg, ego_features=ego)
    vq, pl = VQVAE(cfg).eval(), Planner(cfg).eval()
    lay, tok = Layout(cfg), ActionTokenizer(cfg.actions, cfg.dt_s)
    scenes = [make_scene(cfg, i)[0] for i in range(3)]
    codes = encode_scene_codes(vq, scenes)
    dec = decode(TorchBackend(pl), lay, tok, scenes, codes)
    for b, s in enumerate(scenes):
        prefix = lay.prefix(s.command, codes[b].tolist(), tok.tokenize_history(s.poses.tolist()))
        seq = full_sequence(lay, prefix, dec[b].bev_tokens, dec[b].action_tokens)
        t = lambda v: torch.tensor([v])
        mask = block_mask(seq.types, seq.steps).unsqueeze(0)
        e = torch.tensor([ego_state_values(ego, float(s.speeds[-1]))]) if ego else None
        with torch.no_grad():
            logits, *_ = pl(t(seq.ids), t(seq.steps), t(seq.slots), t(seq.types), mask, *pl.empty_cache(1),
                            ego_state=e)
        q = [i for i, ty in enumerate(seq.types) if ty == TYPE_QUERY]
        v = lay.vocab
        full_bev = logits[0, q, v.bev_start:v.bev_start + v.n_codes].numpy().reshape(cfg.horizon_steps, lay.M, -1)
        np.testing.assert_allclose(full_bev, dec[b].bev_logits, atol=1e-4)
        a_pos = [i - 1 for i, ty in enumerate(seq.types) if ty == TYPE_ACTION and i >= lay.prefix_len()]
        full_act = logits[0, a_pos, v.action_start:v.action_start + v.n_actions].numpy()
        np.testing.assert_allclose(full_act, dec[b].action_logits, atol=1e-4)


@pytest.mark.parametrize("ego", [(), ("speed",)], ids=["plain", "ego_state"])
def test_the_ego_speed_reaches_the_action_distribution_only_with_ego_features(tiny_cfg, ego):
    """Two scenes that differ only in the ego's speed: a planner with the speed feature gives them
    different action distributions; one without it (speed enters only when detokenizing) the same."""
    import dataclasses

    torch.manual_seed(2)
    cfg = dataclasses.replace(tiny_cfg, ego_features=ego)
    vq, pl = VQVAE(cfg).eval(), Planner(cfg).eval()
    with torch.no_grad():  # weights larger than the initialisation's, as a trained planner's are
        for w in pl.parameters():
            w.add_(torch.randn_like(w) * 0.1)
    lay, tok = Layout(cfg), ActionTokenizer(cfg.actions, cfg.dt_s)
    slow = make_scene(cfg, 5)[0]
    fast = dataclasses.replace(slow, speeds=slow.speeds + 15.0)
    codes = encode_scene_codes(vq, [slow, fast])
    bev = decode(TorchBackend(pl), lay, tok, [slow], codes[:1])[0]
    forced = [(bev.bev_tokens, bev.action_tokens)] * 2  # the same tokens in: only the speed differs
    a, b = decode(TorchBackend(pl), lay, tok, [slow, fast], codes, forced=forced)
    p = torch.softmax(torch.from_numpy(a.action_logits), -1)
    q = torch.softmax(torch.from_numpy(b.action_logits), -1)
    tv = 0.5 * float((p - q).abs().sum(-1).max())
    if ego:
        assert tv > 1e-4, tv
    else:
        assert tv == 0.0


def test_decode_is_batch_invariant(tiny_cfg):
    torch.manual_seed(1)
    cfg = tiny_cfg
    vq, pl = VQVAE(cfg).eval(), Planner(cfg).eval()
    lay, tok = Layout(cfg), ActionTokenizer(cfg.actions, cfg.dt_s)
    scenes = [make_scene(cfg, 10 + i)[0] for i in range(3)]
    codes = encode_scene_codes(vq, scenes)
    together = decode(TorchBackend(pl), lay, tok, scenes, codes)
    for i in range(3):
        alone = decode(TorchBackend(pl), lay, tok, scenes[i:i + 1], codes[i:i + 1])[0]
        assert (alone.action_tokens == together[i].action_tokens).all()
        assert (alone.bev_tokens == together[i].bev_tokens).all()
