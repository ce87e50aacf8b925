import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn as nn

from dap_train.data.synthetic import make_scene
from dap_train.model.planner import Planner
from dap_train.model.vqvae import VQVAE
from dap_train.train.bc import SequenceBatch, sampled_inputs
from dap_train.train.sac_bc import (CriticHeads, SACBCConfig, SACBCTrainer, actor_loss, advantage, awac_weights,
                              cql_penalty, critic_diagnostics, critic_loss, entropy, n_step_targets, polyak_update, soft_value,
                              train_sac_bc)


def test_cql_term_on_a_toy_table():
    q = torch.tensor([[1.0, 2.0, 3.0], [0.0, 0.0, 0.0]])
    got = cql_penalty(q, torch.tensor([0, 2]))
    want0 = math.log(math.e + math.e ** 2 + math.e ** 3) - 1.0  # 2.4076
    want1 = math.log(3.0)
    assert got.tolist() == pytest.approx([want0, want1], abs=1e-6)
    # The data action with the largest Q is penalised least.
    assert cql_penalty(q[:1], torch.tensor([2])) < cql_penalty(q[:1], torch.tensor([0]))


def test_awac_weights_on_a_toy_table():
    q = torch.tensor([[0.0, 1.0], [0.0, 1.0]])
    logits = torch.zeros(2, 2)  # π = (½, ½), V = ½
    a = torch.tensor([1, 0])
    assert advantage(q, logits, a).tolist() == pytest.approx([0.5, -0.5])
    w = awac_weights(q, logits, a, temperature=1.0, max_weight=20.0)
    assert w.tolist() == pytest.approx([math.exp(0.5), math.exp(-0.5)], abs=1e-6)
    wc = awac_weights(q, logits, a, temperature=0.1, max_weight=20.0)  # exp(5) = 148 → 20
    assert wc.tolist() == pytest.approx([20.0, math.exp(-5)], abs=1e-6)
    assert not awac_weights(q, logits.requires_grad_(), a, 1.0, 20.0).requires_grad


def test_actor_loss_sums_exactly_and_is_minimised_by_the_boltzmann_policy():
    q = torch.tensor([1.0, 3.0])
    alpha = 0.5
    logits = torch.log(torch.tensor([0.25, 0.75]))
    want = 0.25 * (alpha * math.log(0.25) - 1.0) + 0.75 * (alpha * math.log(0.75) - 3.0)
    assert float(actor_loss(logits, q, alpha)) == pytest.approx(want, abs=1e-6)
    assert float(soft_value(q, logits, alpha)) == pytest.approx(-want, abs=1e-6)
    # KL to the Boltzmann distribution: the minimiser is softmax(Q/α).
    z = torch.zeros(3, requires_grad=True)
    q3 = torch.tensor([0.0, 1.0, -0.5])
    opt = torch.optim.SGD([z], lr=0.5)
    for _ in range(500):
        opt.zero_grad()
        actor_loss(z, q3, 1.0).backward()
        opt.step()
    assert torch.softmax(z, 0).tolist() == pytest.approx(torch.softmax(q3, 0).tolist(), abs=1e-3)
    assert float(actor_loss(z.detach(), q3, 1.0)) == pytest.approx(-float(torch.logsumexp(q3, 0)), abs=1e-4)


def test_n_step_targets_truncate_at_the_horizon():
    r = torch.ones(1, 4)
    v = torch.tensor([[10.0, 20.0, 30.0, 40.0]])
    y = n_step_targets(r, v, gamma=0.5, n=2)
    # y_1 = 1 + ½ + ¼·V(ctx_3); y_2 = 1 + ½ + ¼·V(ctx_4); y_3 = 1 + ½; y_4 = 1.
    assert y.tolist() == [[9.0, 11.5, 1.5, 1.0]]
    y1 = n_step_targets(r, v, gamma=0.9, n=1)  # the paper's one-step y_t = r_t + γ V̄(ctx_{t+1})
    assert y1[0].tolist() == pytest.approx([1 + 0.9 * 20, 1 + 0.9 * 30, 1 + 0.9 * 40, 1.0])


def test_polyak_update_of_the_target_critics():
    src, tgt = nn.Linear(2, 2), nn.Linear(2, 2)
    nn.init.ones_(src.weight), nn.init.zeros_(tgt.weight)
    polyak_update(tgt, src, 0.1)
    assert torch.allclose(tgt.weight, torch.full((2, 2), 0.1))
    polyak_update(tgt, src, 0.1)
    assert torch.allclose(tgt.weight, torch.full((2, 2), 0.19))
    ch = CriticHeads(8, 5)
    assert all(not p.requires_grad for p in ch.target.parameters())
    for a, b in zip(ch.q.parameters(), ch.target.parameters()):
        assert torch.equal(a, b)


def _planner_and_rewarded_batch(cfg):
    """A fresh planner and six synthetic sequences with random per-step rewards (seed 0)."""
    torch.manual_seed(0)
    samples = [make_scene(cfg, i) for i in range(6)]
    vq, pl = VQVAE(cfg).eval(), Planner(cfg)
    rewards = np.random.default_rng(0).uniform(0, 1, (6, cfg.horizon_steps)).astype(np.float32)
    return pl, SequenceBatch(cfg, vq, [s for s, _ in samples], [m["future"] for _, m in samples], rewards=rewards)


def test_trainer_steps_on_a_planner(tiny_cfg):
    cfg = tiny_cfg
    pl, sb = _planner_and_rewarded_batch(cfg)
    assert sb.actions.shape == (6, cfg.horizon_steps) and sb.rewards.shape == (6, cfg.horizon_steps)
    critics = CriticHeads.for_planner(pl)
    tr = SACBCTrainer(pl, critics, SACBCConfig(lr=3e-3))
    before = [p.clone() for p in critics.target.parameters()]
    idx = torch.arange(6)
    first = tr.step(sb, idx)
    for _ in range(15):
        last = tr.step(sb, idx)
    for k in ("total", "sac", "critic", "actor", "bc", "cql", "td", "bev", "awac_w"):
        assert math.isfinite(last[k]), k
    assert last["td"] < first["td"]
    assert any(not torch.equal(a, b) for a, b in zip(before, critics.target.parameters()))
    assert not pl.ln_f._forward_hooks, "the hidden-state hook is removed after each pass"


def test_stage2_can_train_on_its_own_bev_predictions(tiny_cfg):
    """sampled_bev replaces the BEV inputs (never the actions) by the planner's greedy predictions,
    and the trainer still learns its critics on them."""
    cfg = tiny_cfg
    pl, sb = _planner_and_rewarded_batch(cfg)
    idx = torch.arange(6)
    g = torch.Generator().manual_seed(0)
    ids = sampled_inputs(pl, sb, idx, 1.0, 0.0, g)
    assert torch.equal(ids[:, sb.a_target_pos], sb.ids[idx][:, sb.a_target_pos]), "actions stay logged"
    assert not torch.equal(ids[:, sb.v_target_pos], sb.ids[idx][:, sb.v_target_pos])
    voc = sb.vocab
    assert int(ids[:, sb.v_target_pos].min()) >= voc.bev_start
    assert int(ids[:, sb.v_target_pos].max()) < voc.bev_start + voc.n_codes
    keep = sampled_inputs(pl, sb, idx, 0.0, 0.0, g)
    assert torch.equal(keep, sb.ids[idx])
    tr = SACBCTrainer(pl, CriticHeads.for_planner(pl), SACBCConfig(lr=3e-3, sampled_bev=1.0))
    first = tr.step(sb, idx, g=g)
    for _ in range(15):
        last = tr.step(sb, idx, g=g)
    assert math.isfinite(last["total"]) and last["td"] < first["td"]


def test_entropy_and_critic_diagnostics_on_toy_tables():
    assert float(entropy(torch.zeros(4))) == pytest.approx(math.log(4))
    assert float(entropy(torch.tensor([0.0, -50.0, -50.0]))) == pytest.approx(0.0, abs=1e-6)
    # Two critics, two states, three actions; min_i Q ranks action 2 first in state 0 and action 0
    # first in state 1; the logged actions are 2 and 1.
    q = torch.tensor([[[0.0, 1.0, 3.0], [2.0, 1.0, 0.0]],
                      [[0.5, 1.0, 2.0], [3.0, 0.5, 0.0]]])
    d = critic_diagnostics(q, torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]), torch.tensor([2, 1]))
    assert d["q_argmax_is_logged"] == 0.5 and d["logged_rank"] == 0.5 and d["pi_argmax_is_logged"] == 1.0


def test_critic_pretraining_fits_the_critics_and_leaves_the_planner(tiny_cfg):
    cfg = tiny_cfg
    pl, sb = _planner_and_rewarded_batch(cfg)
    before = {k: v.clone() for k, v in pl.state_dict().items()}
    c = SACBCConfig(critic_pretrain_steps=60, critic_pretrain_rows=6, critic_pretrain_batch=6,
                    critic_pretrain_lr=3e-3)
    tr = SACBCTrainer(pl, CriticHeads.for_planner(pl), c)
    g = torch.Generator().manual_seed(0)
    logits, hidden = tr.features(sb, torch.arange(6), g)
    assert logits.shape == (6, cfg.horizon_steps, sb.vocab.n_actions) and hidden.shape[:2] == (6, cfg.horizon_steps)
    one = SACBCTrainer(pl, CriticHeads.for_planner(pl), replace(c, critic_pretrain_steps=1))
    fresh = one.pretrain_critics(sb, torch.Generator().manual_seed(0), log=lambda m: None)
    parts = tr.pretrain_critics(sb, g, log=lambda m: None)
    assert parts["td"] < 0.2 * fresh["td"]  # 60 steps fit six rows that one step does not
    assert 0.0 <= parts["q_argmax_is_logged"] <= 1.0 and parts["stage1_entropy"] > 0
    assert all(torch.equal(before[k], v) for k, v in pl.state_dict().items()), "the planner is not trained"
    # The rows' features were cached: the hidden-state hook is gone.
    assert not pl.ln_f._forward_hooks
    # train_sac_bc runs the pre-training first and reports it.
    _, losses = train_sac_bc(pl, sb, 2, batch=3, cfg=c, log=lambda m: None)
    assert math.isfinite(losses["pretrain_held_td"]) and "pretrain_logged_rank" in losses


@pytest.mark.parametrize("target, falls", [(0.01, True), (50.0, False)])
def test_automatic_temperature_moves_alpha_towards_the_entropy_target(tiny_cfg, target, falls):
    """α falls while the policy is more spread out than H̄ and rises while it is less."""
    cfg = tiny_cfg
    pl, sb = _planner_and_rewarded_batch(cfg)
    tr = SACBCTrainer(pl, CriticHeads.for_planner(pl), SACBCConfig(alpha=0.1, entropy_target=target, alpha_lr=0.05))
    idx = torch.arange(6)
    tr.step(sb, idx, actor=False)
    assert tr.alpha == pytest.approx(0.1), "the critic warm-up leaves α"
    h1 = tr.target_entropy
    assert h1 == pytest.approx(target * tr.losses(sb, idx)[1]["entropy"], rel=0.2)
    for _ in range(5):
        parts = tr.step(sb, idx)
    assert (tr.alpha < 0.1) == falls and math.isfinite(parts["alpha"])
    fixed = SACBCTrainer(pl, CriticHeads.for_planner(pl), SACBCConfig(alpha=0.1))
    fixed.step(sb, idx)
    assert fixed.alpha == pytest.approx(0.1) and fixed.alpha_opt is None


def test_automatic_temperature_stops_at_its_ceiling(tiny_cfg):
    """An unreachable entropy target raises α only up to alpha_max."""
    pl, sb = _planner_and_rewarded_batch(tiny_cfg)
    c = SACBCConfig(alpha=0.1, entropy_target=50.0, alpha_lr=0.5, alpha_max=0.3)
    tr = SACBCTrainer(pl, CriticHeads.for_planner(pl), c)
    idx = torch.arange(6)
    tr.step(sb, idx, actor=False)
    seen = []
    for _ in range(8):
        tr.step(sb, idx)
        seen.append(tr.alpha)
    assert max(seen) == pytest.approx(0.3, rel=1e-5), seen  # reached the ceiling, never past it
    assert all(a <= 0.3 * (1 + 1e-5) for a in seen)
    with pytest.raises(ValueError, match="alpha_max"):
        SACBCTrainer(pl, CriticHeads.for_planner(pl), SACBCConfig(entropy_target=1.0, alpha_max=0.0))


def test_counterfactual_term_on_a_toy_table():
    """λ_cf · ½ Σ_i mean_k (Q_i(s, a_k) − (y + Δ_k))² is added to the critic loss, exactly."""
    critics = CriticHeads(4, 5)
    h, logits = torch.randn(2, 3, 4), torch.randn(2, 3, 5)
    actions, rewards = torch.tensor([[0, 1, 2], [3, 4, 0]]), torch.rand(2, 3)
    cand = torch.tensor([[[1, 2], [0, 3], [4, 1]], [[0, 1], [2, 3], [1, 4]]])
    delta = torch.randn(2, 3, 2)
    c = SACBCConfig(lambda_cf=0.5)
    base, p0 = critic_loss(critics, h, logits, actions, rewards, c, 0.05)
    total, p = critic_loss(critics, h, logits, actions, rewards, c, 0.05, (cand, delta))
    q = p["q"].detach()
    manual = torch.zeros(2, 3)
    for i in range(2):
        for b in range(2):
            for t in range(3):
                manual[b, t] += 0.5 * ((q[i, b, t, cand[b, t]] - (p["y"][b, t] + delta[b, t])) ** 2).mean()
    torch.testing.assert_close(p["cf"].detach(), manual)
    torch.testing.assert_close(total.detach(), base.detach() + 0.5 * manual.mean())
    assert "cf" not in p0


def test_counterfactual_targets_teach_the_critics_which_detours_cost(tiny_cfg):
    """Pre-trained with the counterfactual term, the critics value the candidates whose Δ is +2
    above the logged action and those whose Δ is −2 below it; the term needs the batch's targets."""
    cfg = tiny_cfg
    pl, sb = _planner_and_rewarded_batch(cfg)
    A, T = sb.vocab.n_actions, cfg.horizon_steps
    g = torch.Generator().manual_seed(1)
    cand = torch.stack([torch.stack([torch.randperm(A, generator=g)[:8] for _ in range(T)]) for _ in range(6)])
    cand = torch.where(cand == sb.actions.unsqueeze(-1), (cand + 1) % A, cand)  # never the logged one
    delta = torch.where(torch.arange(8) % 2 == 0, 2.0, -2.0).expand(6, T, 8).clone()
    c = SACBCConfig(critic_pretrain_steps=300, critic_pretrain_rows=6, critic_pretrain_batch=6,
                    critic_pretrain_lr=3e-3, counterfactual_actions=8)
    tr = SACBCTrainer(pl, CriticHeads.for_planner(pl), c)
    try:
        tr.pretrain_critics(sb, torch.Generator().manual_seed(0), log=lambda m: None)
        raise AssertionError("pre-training without counterfactual targets in the batch must fail")
    except ValueError as e:
        assert "counterfactual" in str(e)
    sb.cf_actions, sb.cf_delta = cand, delta
    parts = tr.pretrain_critics(sb, torch.Generator().manual_seed(0), log=lambda m: None)
    assert "cf" in parts and "q_bad_detour_below_logged" in parts
    with torch.no_grad():
        _, hidden = tr.features(sb, torch.arange(6))
        q = tr.critics(hidden).min(0).values
    above = q.gather(-1, cand) > q.gather(-1, sb.actions.unsqueeze(-1))
    good = delta > 0
    assert above[good].float().mean() > 0.9 and (~above[~good]).float().mean() > 0.9
