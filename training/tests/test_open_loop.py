import numpy as np
import pytest

from dap_train.eval.open_loop.metrics import (bev_token_accuracy, collision_steps, constant_velocity, displacement_metrics,
                                      evaluate, evaluate_baseline, lane_constant_velocity, offroad_steps, paired_difference, scene_outcomes)
from dap_train.data.sample import Lane
from scene_builders import make_sample, straight_future


def test_l2_ade_fde_on_known_offsets():
    gt = straight_future(10.0, T=8)[None, :, :3]
    pred = gt.copy()
    pred[0, :, 1] += np.arange(1, 9) * 0.5  # e_t = 0.5·t
    m = displacement_metrics(pred, gt, dt=0.5)
    assert m["l2_1s"] == pytest.approx(1.0) and m["l2_2s"] == pytest.approx(2.0)
    assert m["l2_3s"] == pytest.approx(3.0) and m["l2_4s"] == pytest.approx(4.0)
    assert m["l2_avg_1s"] == pytest.approx(0.75)  # mean(0.5, 1.0)
    assert m["l2_avg_4s"] == pytest.approx(2.25)  # mean(0.5 … 4.0)
    assert m["l2_avg"] == pytest.approx(np.mean([0.75, 1.25, 1.75, 2.25]))
    assert m["ade"] == pytest.approx(2.25) and m["fde"] == pytest.approx(4.0)
    assert m["l2_per_step"] == pytest.approx(list(np.arange(1, 9) * 0.5))


def _stopped_car():
    """A stopped 5 m car ahead at x = 18 in the ego lane: the braking GT `stop` (x ≤ 10) stops
    short; the plan at speed `fut` (x = 5, 10, 15, 20) reaches it from step 3."""
    fut = straight_future(10.0, T=4)
    stop = fut.copy()
    stop[:, 0] = [4.0, 7.0, 9.0, 10.0]
    car = np.zeros((4, 1, 6), np.float32)
    car[:, 0] = [18.0, 0.0, 0.0, 5.0, 2.0, 0.0]
    return fut, stop, car


def test_collision_and_offroad_cases():
    fut, stop, car = _stopped_car()
    s = make_sample(stop, agents=car)
    assert not collision_steps(stop[:, :3], s).any()
    hit = collision_steps(fut[:, :3], s)
    assert hit.tolist() == [False, False, True, True]
    # A plan that swerves off the only lane (4 m wide, centred on y = 0) and past the car.
    off = fut[:, :3].copy()
    off[:, 1] = [0.0, 1.0, 2.5, 4.0]
    assert offroad_steps(off, s).tolist() == [False, False, True, True]
    res = evaluate(np.stack([fut[:, :3], off, stop[:, :3]]), [s, s, s])
    assert not collision_steps(off, s).any()
    assert res["collision_rate"] == pytest.approx(1 / 3)
    assert res["collision_rate_1s"] == 0.0 and res["collision_rate_2s"] == pytest.approx(1 / 3)
    assert res["offroad_rate"] == pytest.approx(1 / 3)
    assert res["collision_excluded"] == 0 and res["offroad_excluded"] == 0


def test_scenes_whose_ground_truth_collides_are_excluded():
    fut = straight_future(10.0, T=4)
    car = np.zeros((4, 1, 6), np.float32)
    car[:, 0] = [10.0, 0.0, 0.0, 5.0, 2.0, 0.0]
    s = make_sample(fut, agents=car)
    res = evaluate(fut[None, :, :3], [s])
    assert res["collision_excluded"] == 1 and res["collision_rate"] is None


def test_constant_velocity_baseline_and_bev_accuracy():
    s = make_sample(straight_future(8.0, T=4))
    np.testing.assert_allclose(constant_velocity(s)[:, 0], [4, 8, 12, 16])
    r = evaluate_baseline([s])
    assert r["ade"] == pytest.approx(0.0, abs=1e-6) and r["collision_rate"] == 0.0
    assert bev_token_accuracy(np.array([[1, 2], [3, 4]]), np.array([[1, 2], [0, 4]])) == 0.75


def _lane(centre: np.ndarray, width: float = 4.0) -> Lane:
    c = np.asarray(centre, np.float32)
    return Lane(id="l", width=width, left_type="none", right_type="none", centre=c, left=c, right=c)


def test_the_lane_baseline_follows_the_ego_lane_at_the_current_speed():
    s = make_sample(straight_future(8.0, T=4))
    # The ego 1 m right of a straight lane's centre: projected onto it, 4 m per step along it.
    s.lanes = [_lane([[-20.0, 1.0], [100.0, 1.0]])]
    np.testing.assert_allclose(lane_constant_velocity(s), [[4, 1, 0], [8, 1, 0], [12, 1, 0], [16, 1, 0]], atol=1e-5)
    # A lane turning left by 90° after 6 m (a quarter turn on two segments): the arc length is
    # held, and the yaw is the segment's; past the lane's end the ego goes straight on.
    s.lanes = [_lane([[-10.0, 0.0], [6.0, 0.0], [6.0, 8.0]])]
    out = lane_constant_velocity(s)
    np.testing.assert_allclose(out[:, :2], [[4, 0], [6, 2], [6, 6], [6, 10]], atol=1e-5)
    np.testing.assert_allclose(out[:, 2], [0, np.pi / 2, np.pi / 2, np.pi / 2], atol=1e-6)
    # The lane of the other direction, even nearer, is not the ego's; with no lane of its
    # direction the baseline is constant velocity.
    s.lanes = [_lane([[100.0, 0.0], [-20.0, 0.0]]), _lane([[-20.0, 3.0], [100.0, 3.0]])]
    np.testing.assert_allclose(lane_constant_velocity(s)[:, 1], [3, 3, 3, 3], atol=1e-5)
    s.lanes = [_lane([[100.0, 0.0], [-20.0, 0.0]])]
    np.testing.assert_allclose(lane_constant_velocity(s), constant_velocity(s))
    assert evaluate_baseline([s], baseline="lane_constant_velocity")["ade"] == pytest.approx(0.0, abs=1e-6)


def test_scene_outcomes_agree_with_the_aggregates():
    fut, stop, car = _stopped_car()
    s = make_sample(stop, agents=car, seed=7)
    trajs = np.stack([fut[:, :3], stop[:, :3]])
    o = scene_outcomes(trajs, [s, s])
    assert o["collision"].tolist() == [1.0, 0.0] and o["episode"].tolist() == [7, 7]
    np.testing.assert_allclose(o["l2_4s"], [10.0, 0.0])
    assert np.nanmean(o["collision"]) == evaluate(trajs, [s, s])["collision_rate"]
    # A scene whose logged future collides is excluded (NaN), as from the rate.
    hit = make_sample(fut, agents=car)
    assert np.isnan(scene_outcomes(fut[None, :, :3], [hit])["collision"][0])
    _, out = evaluate_baseline([s], outcomes=True)
    assert out["collision"].tolist() == [1.0]


def test_paired_difference_counts_discordant_scenes_and_resamples_episodes():
    same = np.array([0.0, 1.0, 0.0, 1.0])
    r = paired_difference(same, same, [0, 0, 1, 1])
    assert r["diff"] == 0.0 and r["ci95"] == [0.0, 0.0] and r["only_a"] == r["only_b"] == 0
    # 10 episodes of 5 scenes; b collides where a does not in all of episode 0 and in one scene of
    # episode 1, a where b does not in one scene of episode 2: b − a = (5 + 1 − 1) / 50.
    a, b = np.zeros(50), np.zeros(50)
    b[:5] = 1
    b[5] = 1
    a[10] = 1
    groups = np.repeat(np.arange(10), 5)
    r = paired_difference(a, b, groups)
    assert r["diff"] == pytest.approx(0.1) and r["only_a"] == 1 and r["only_b"] == 6
    assert r["groups"] == 10 and r["scenes"] == 50
    lo, hi = r["ci95"]
    assert lo < 0.1 < hi
    # Resampling scenes as if independent gives a narrower interval than resampling episodes.
    lo_s, hi_s = paired_difference(a, b, np.arange(50))["ci95"]
    assert hi - lo > 1.3 * (hi_s - lo_s)
    # Excluded scenes (NaN in both) do not count; excluded in one only is an error.
    a2, b2 = np.append(a, np.nan), np.append(b, np.nan)
    assert paired_difference(a2, b2, np.append(groups, 11))["scenes"] == 50
    with pytest.raises(ValueError, match="exclude different scenes"):
        paired_difference(np.append(a, np.nan), np.append(b, 0.0), np.append(groups, 11))
    with pytest.raises(ValueError, match="shapes"):
        paired_difference(a, b[:-1], groups)
