import numpy as np
import torch

from dap_train.train.rewards import (RewardConfig, batch_rewards, box_corners, box_distance, boxes_overlap,
                               kinematics, step_rewards)
from scene_builders import make_sample, straight_future


def test_centred_is_better_than_offset():
    s = make_sample(straight_future(10.0))
    centred = straight_future(10.0)[:, :3]
    offset = centred + [0, 1.0, 0]
    rc, ro = step_rewards(centred, s), step_rewards(offset, s)
    np.testing.assert_allclose(rc["r_ctr"], 1.0)
    np.testing.assert_allclose(ro["r_ctr"], 1 - 1.0 / RewardConfig().sigma_ctr)  # [1 − d/σ]_+ = 0.5
    assert (rc["reward"] > ro["reward"]).all()
    far = centred + [0, 3.0, 0]
    np.testing.assert_allclose(step_rewards(far, s)["r_ctr"], 0.0)  # clipped by [·]_+


def test_near_an_obstacle_is_worse_than_clear():
    fut = straight_future(10.0)
    T = len(fut)
    # A stopped 5 × 2 m car in the next lane, its side 1 m from the ego's side at every step.
    near = np.zeros((T, 1, 6), np.float32)
    near[:, 0] = [10.0, 3.0, 0, 5.0, 2.0, 0]
    near[:, 0, 0] = fut[:, 0]
    clear = near.copy()
    clear[:, 0, 1] = 30.0
    rn = step_rewards(fut[:, :3], make_sample(fut, agents=near))
    rf = step_rewards(fut[:, :3], make_sample(fut, agents=clear))
    np.testing.assert_allclose(rn["d_clr"], 1.0, atol=1e-6)
    np.testing.assert_allclose(rn["r_clr"], 1.0 / RewardConfig().sigma_clr)
    np.testing.assert_allclose(rf["r_clr"], 1.0)  # saturated
    assert (rn["reward"] < rf["reward"]).all()
    hit = near.copy()
    hit[:, 0, 1] = 0.5
    np.testing.assert_allclose(step_rewards(fut[:, :3], make_sample(fut, agents=hit))["r_clr"], 0.0)


def test_comfort_penalises_jerk_and_is_masked_at_low_speed():
    dt = 0.5
    smooth = straight_future(10.0)
    k = kinematics(smooth[:, :3], dt, v0=10.0)
    np.testing.assert_allclose(k["v"], 10.0)
    np.testing.assert_allclose(k["da"], 0.0, atol=1e-9)
    assert (step_rewards(smooth[:, :3], make_sample(smooth))["r_comf"] == 0).all()
    # Speeds 10, 12, 12, 12: a = 0, 4, 0, 0 → Δa = 0, 4, −4, 0.
    x = np.cumsum([5.0, 6.0, 6.0, 6.0])
    jerky = np.stack([x, np.zeros(4), np.zeros(4)], 1)
    r = step_rewards(jerky, make_sample(smooth))
    np.testing.assert_allclose(r["r_comf"], [0, -0.4, -0.4, 0], atol=1e-9)  # λ_Δa = 0.1
    # The same velocity changes at crawling speed (< ε_spd = 0.5 m/s) are not penalised.
    slow = jerky / 100.0
    rs = step_rewards(slow, make_sample(straight_future(0.1), speed=0.1))
    assert not rs["moving"].any() and (rs["r_comf"] == 0).all()
    # Yaw-rate change: α = Δω/dt, penalised with λ_α = 0.5.
    turn = smooth[:, :3].copy()
    turn[2:, 2] = 0.1
    ra = step_rewards(turn, make_sample(smooth))
    np.testing.assert_allclose(ra["r_comf"], [0, 0, -0.5 * 0.4, -0.5 * 0.4], atol=1e-9)


def test_oriented_boxes_and_batching():
    a = box_corners(0, 0, 0, 4, 2)
    assert boxes_overlap(a, box_corners(3.0, 0, np.pi / 4, 2, 2))
    assert not boxes_overlap(a, box_corners(3.5, 0, np.pi / 4, 2, 2))  # its tip at x = 2.09
    assert not boxes_overlap(a, box_corners(4.0, 0, 0, 2, 2))
    np.testing.assert_allclose(box_distance(a, box_corners(4.0, 0, 0, 2, 2)), 1.0)
    fut = straight_future(10.0)
    ss = [make_sample(fut), make_sample(fut)]
    trajs = torch.tensor(np.stack([fut[:, :3], fut[:, :3] + [0, 1, 0]]))
    r = batch_rewards(trajs, ss)
    assert r.shape == (2, 4) and (r[0] > r[1]).all()


def test_progress_and_collision_terms():
    """w_prog rewards keeping the expert's pace, w_col penalises every step in contact; both are
    off in the paper's reward."""
    cfg = RewardConfig(w_prog=1.0, w_col=5.0)
    fut = straight_future(10.0)
    s = make_sample(fut)
    pace = step_rewards(fut[:, :3], s, cfg)
    slow = step_rewards(straight_future(5.0)[:, :3], s, cfg)
    np.testing.assert_allclose(pace["r_prog"], 1.0, atol=1e-6)
    np.testing.assert_allclose(slow["r_prog"][1:], 0.5, atol=1e-6)
    assert (pace["reward"] > slow["reward"]).all()
    paper = step_rewards(straight_future(5.0)[:, :3], s)
    np.testing.assert_allclose(paper["reward"], slow["reward"] - slow["r_prog"], atol=1e-9)
    hit = np.zeros((len(fut), 1, 6), np.float32)
    hit[:, 0] = [0.0, 0.5, 0, 5.0, 2.0, 0]
    hit[:, 0, 0] = fut[:, 0]
    rh = step_rewards(fut[:, :3], make_sample(fut, agents=hit), cfg)
    np.testing.assert_allclose(rh["r_col"], -1.0)
    np.testing.assert_allclose(rh["reward"], pace["reward"] - 1.0 - 5.0, atol=1e-6)  # r_clr 1 → 0, and −5
