"""Counterfactual returns of unlogged actions (dap_train.train.counterfactual) on hand-built scenes."""
import numpy as np

from dap_train.config import ActionSpec
from dap_train.model.action_tokens import ActionTokenizer
from dap_train.train import counterfactual as cf
from dap_train.train.rewards import RewardConfig, clearance, step_rewards
from scene_builders import make_sample, straight_future

TOK = ActionTokenizer(ActionSpec(), 0.5)


def _straight_scene(agents=None, T=4, speed=10.0):
    fut = straight_future(speed, T)
    s = make_sample(fut, agents=agents)
    return s, np.array(TOK.fit_future(speed, fut[:, :4].tolist()))


def test_rollout_integrates_like_detokenize():
    rng = np.random.default_rng(0)
    for _ in range(5):
        toks = rng.integers(0, TOK.num_tokens, 6)
        st = cf.rollout(TOK, toks, 7.0)
        ref = TOK.detokenize(toks.tolist(), 7.0)
        np.testing.assert_allclose(st[1:, 0], [r["x"] for r in ref], atol=1e-9)
        np.testing.assert_allclose(st[1:, 1], [r["y"] for r in ref], atol=1e-9)
        np.testing.assert_allclose(st[1:, 3], [r["speed"] for r in ref], atol=1e-9)


def test_candidates_are_distinct_reproducible_and_half_near_the_logged_action():
    logged = np.array([TOK.pack(0.0, 0.0), TOK.pack(0.2, 4.0), TOK.pack(-0.2, -6.0), TOK.pack(0.01, 1.0)] * 2)
    a = cf.candidate_actions("scene-1", logged, TOK.n_kappa, TOK.n_accel, 64, 0)
    assert a.shape == (8, 64) and all(len(set(r)) == 64 for r in a.tolist())
    assert not (a == logged[:, None]).any()
    assert a.min() >= 0 and a.max() < TOK.num_tokens
    dk = np.abs(a // TOK.n_accel - (logged // TOK.n_accel)[:, None])
    da = np.abs(a % TOK.n_accel - (logged % TOK.n_accel)[:, None])
    near = (dk <= 3) & (da <= 3)
    interior = np.array([True, False, False, True] * 2)
    assert near[interior, :32].all()  # 7 × 7 − 1 = 48 neighbours: the first half of the 64 is near
    assert near[~interior, :15].all()  # a corner of the grid has 4 × 4 − 1 of them, all taken
    assert np.array_equal(a, cf.candidate_actions("scene-1", logged, TOK.n_kappa, TOK.n_accel, 64, 0))
    assert not np.array_equal(a, cf.candidate_actions("scene-2", logged, TOK.n_kappa, TOK.n_accel, 64, 0))


def test_the_logged_action_has_no_difference_and_a_swerve_costs():
    s, toks = _straight_scene()
    straight = TOK.pack(0.0, 0.0)
    assert (toks == straight).all()
    swerve = TOK.pack(0.2, 0.0)  # the sharpest left curvature at constant speed
    cand = np.array([[straight, swerve]] * len(toks))
    d = cf.deltas(s, toks, cand, TOK, 0.95, 3)
    np.testing.assert_allclose(d[:, 0], 0.0, atol=1e-6)
    assert (d[:, 1] < -0.1).all()  # off the centre line and a yaw rate change


def test_accelerating_towards_the_lead_car_costs_more_than_braking():
    # A car 9 m ahead at the ego's speed: the gap between the boxes is 4 m, under σ_clr = 5 m.
    T, v = 4, 10.0
    fut = straight_future(v, T)
    lead = np.zeros((T, 1, 6), np.float32)
    lead[:, 0] = [0, 0, 0, 5.0, 2.0, v]
    lead[:, 0, 0] = fut[:, 0] + 9.0
    s, toks = _straight_scene(lead, T, v)
    up, down = TOK.pack(0.0, 2.0), TOK.pack(0.0, -2.0)
    cand = np.array([[up, down]] * T)
    d = cf.deltas(s, toks, cand, TOK, 0.95, 3)
    assert (d[:, 0] < d[:, 1] - 0.01).all()  # closer to the lead car: less clearance
    # Without the lead car the two detours cost the same (the same |Δa|, no clearance term).
    s_free, _ = _straight_scene(None, T, v)
    d_free = cf.deltas(s_free, toks, cand, TOK, 0.95, 3)
    np.testing.assert_allclose(d_free[:, 0], d_free[:, 1], atol=1e-6)


def test_vectorised_rewards_equal_one_trajectory_at_a_time():
    """step_rewards over many trajectories (with the far-agent shortcut) is step_rewards one by one,
    and the shortcut leaves the saturated reward exact."""
    T = 4
    fut = straight_future(10.0, T)
    agents = np.zeros((T, 3, 6), np.float32)
    agents[:, :] = [[0, 0, 0, 5, 2, 10], [0, 3.5, 0, 5, 2, 10], [0, 40, 0, 5, 2, 10]]
    agents[:, :, 0] = fut[:, :1] + [[6.0, 0.0, 0.0]]
    s = make_sample(fut, agents=agents)
    rng = np.random.default_rng(1)
    trajs = fut[None, :, :3] + rng.normal(0, 1.0, (32, T, 3)) * [1, 1, 0.05]
    many = step_rewards(trajs, s)
    one = np.stack([step_rewards(t, s)["reward"] for t in trajs])
    np.testing.assert_allclose(many["reward"], one)
    exact = clearance(trajs, s)  # every pair measured
    np.testing.assert_allclose(np.minimum(many["d_clr"], 5.0), np.minimum(exact, 5.0))
    assert (many["d_clr"] <= np.maximum(exact, 5.0) + 1e-9).all()  # a lower bound where it saturates
    unsat = step_rewards(trajs, s, RewardConfig(clr_saturate=False))["d_clr"]
    np.testing.assert_allclose(unsat, exact)
