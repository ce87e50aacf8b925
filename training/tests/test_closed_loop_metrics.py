"""PDMS pieces of the closed-loop harness (dap_train.eval.closed_loop.metrics) on hand-built trajectories."""
import math

import numpy as np
import pytest

from dap_train.data.raster import MapLayers
from dap_train.eval.closed_loop import metrics as M

DT = 0.1


def straight_road(length=200.0, width=4.0, lanes=1):
    centres = [np.array([[0.0, -i * width], [length, -i * width]]) for i in range(lanes)]
    return MapLayers(centres, [width] * lanes, [])


def dac_of(xs, ys, yaws, layers, length=5.0, width=2.0):
    ok = []
    for x, y, yaw in zip(xs, ys, yaws):
        c = M.box_corners(x, y, yaw, length, width)
        ok.append(M.points_on_drivable(c, layers.tube_a, layers.tube_b, layers.tube_hw, layers.joint,
                                       layers.joint_hw, margin=M.DAC_MARGIN_M).all())
    return M.drivable_compliance(ok)


def test_driving_in_the_lane_keeps_dac():
    lay = straight_road()
    x = np.arange(0, 100, 2.0) + 5
    assert dac_of(x, np.zeros_like(x), np.zeros_like(x), lay) == 1.0


def test_leaving_the_road_gives_dac_zero():
    lay = straight_road()
    x = np.arange(0, 100, 2.0) + 5
    y = np.linspace(0.0, 6.0, len(x))  # drifts 6 m to the left of a 4 m lane
    assert dac_of(x, y, np.full_like(x, math.atan2(6.0, 100.0)), lay) == 0.0


W = M.COMFORT_WINDOW  # NAVSIM's 4 s plan: 41 states at 10 Hz
T = np.arange(W) * DT


def checks(lon_acc=None, lat_acc=None, yaw=None) -> dict:
    z = np.zeros(W)
    return M.comfort_checks(DT, z if lon_acc is None else lon_acc, z if lat_acc is None else lat_acc,
                            z if yaw is None else yaw)


def test_steady_driving_passes_every_comfort_check():
    assert all(checks().values())
    c, info = M.comfort(DT, np.full(300, 15.0), np.zeros(300))
    assert c == 1.0 and info["windows"] == len(M.comfort_windows(300, 5)) and not any(info["failed"].values())


@pytest.mark.parametrize("key,bound,make", [
    ("lon_acc", M.MAX_LON_ACCEL, lambda v: dict(lon_acc=np.full(W, v))),
    ("lon_acc", M.MIN_LON_ACCEL, lambda v: dict(lon_acc=np.full(W, v))),
    ("lat_acc", M.MAX_ABS_LAT_ACCEL, lambda v: dict(lat_acc=np.full(W, v))),
    ("lat_acc", -M.MAX_ABS_LAT_ACCEL, lambda v: dict(lat_acc=np.full(W, v))),
    # The jerk is the rate of change of the acceleration's magnitude: a lateral ramp.
    ("jerk", M.MAX_ABS_MAG_JERK, lambda v: dict(lat_acc=v * T)),
    ("lon_jerk", M.MAX_ABS_LON_JERK, lambda v: dict(lon_acc=v * T)),
    ("lon_jerk", -M.MAX_ABS_LON_JERK, lambda v: dict(lon_acc=v * T)),
    ("yaw_rate", M.MAX_ABS_YAW_RATE, lambda v: dict(yaw=v * T)),
    ("yaw_rate", -M.MAX_ABS_YAW_RATE, lambda v: dict(yaw=v * T)),
    ("yaw_acc", M.MAX_ABS_YAW_ACCEL, lambda v: dict(yaw=0.5 * v * T ** 2)),
    ("yaw_acc", -M.MAX_ABS_YAW_ACCEL, lambda v: dict(yaw=0.5 * v * T ** 2)),
])
def test_each_comfort_bound_holds_just_inside_and_fails_just_outside(key, bound, make):
    inward = -np.sign(bound) * 0.01
    assert checks(**make(bound + inward))[key], f"{key} at {bound + inward}"
    assert not checks(**make(bound - inward))[key], f"{key} at {bound - inward}"


def test_comfort_signals_are_smoothed_as_navsim_smooths_them():
    # A single 0.1 s spike of -6 m/s² inside a 4 s window is smoothed away (order-2 fit over the
    # whole window), while a sustained -4.2 m/s² is not.
    spike = np.zeros(W)
    spike[20] = -6.0
    assert checks(lon_acc=spike)["lon_acc"]
    assert not checks(lon_acc=np.full(W, -4.2))["lon_acc"]


def test_episode_comfort_scores_every_window():
    assert M.comfort_windows(100, 5) == [(k, k + W) for k in range(0, 60, 5)] + [(59, 100)]
    assert M.comfort_windows(30, 5) == [(0, 30)]
    # Braking at 5 m/s² for 2 s in the middle of a 30 s episode fails the windows around it.
    n = 300
    acc = np.zeros(n)
    acc[150:170] = -5.0
    v = 20.0 + np.concatenate([[0.0], np.cumsum(acc[:-1] * DT)])
    c, info = M.comfort(DT, v, np.zeros(n))
    assert c == 0.0 and 0 < info["failed"]["lon_acc"] < info["windows"]
    # The accelerations of executed states: the forward difference of the speed, and v·ψ̇.
    ax, ay = M.executed_accelerations(DT, v, 0.02 * np.arange(n) * DT)
    assert np.allclose(ax[:-1], acc[:-1]) and np.allclose(ay, v * 0.02)


def test_savgol_derivatives_are_exact_on_a_parabola():
    y = 3.0 + 2.0 * T - 0.7 * T ** 2
    assert np.allclose(M._savgol(y, 5, 2, deriv=1, delta=DT), 2.0 - 1.4 * T, atol=1e-9)
    assert np.allclose(M._savgol(y, 5, 3, deriv=2, delta=DT), -1.4, atol=1e-9)


def test_standing_still_makes_no_progress():
    route = np.array([[0.0, 0.0], [50.0, 0.0], [50.0, 50.0]])
    s = [M.project_on_polyline(route, (10.0, 0.3)) for _ in range(40)]
    progress = s[-1] - s[0]
    assert progress == pytest.approx(0.0, abs=1e-12)
    assert M.ego_progress(progress, 120.0) == pytest.approx(0.0, abs=1e-12)
    # The expert's own progress scores 1; more than the expert is clipped to 1; a reference
    # under 5 m (the expert stood too) gives 1, as in NAVSIM.
    assert M.ego_progress(120.0, 120.0) == 1.0 and M.ego_progress(200.0, 120.0) == 1.0
    assert M.ego_progress(0.0, 2.0) == 1.0


def test_progress_follows_the_route_around_a_corner():
    route = np.array([[0.0, 0.0], [50.0, 0.0], [50.0, 50.0]])
    s = M.project_on_polyline(route, (50.5, 20.0), near_s=60.0)
    assert s == pytest.approx(70.0, abs=1e-9)


def test_pdms_formula():
    assert M.pdms(1, 1, 1, 1, 1) == pytest.approx(1.0)
    assert M.pdms(0, 1, 1, 1, 1) == 0.0 and M.pdms(1, 0, 1, 1, 1) == 0.0
    assert M.pdms(1, 1, 0, 1, 1) == pytest.approx(7 / 12)
    assert M.pdms(1, 1, 1, 0.5, 0) == pytest.approx((5 + 2.5) / 12)
    assert M.pdms(0.5, 1, 1, 1, 1) == pytest.approx(0.5)


EGO = (5.0, 2.0)  # length, width


def straight_plan(speed: float):
    t = np.arange(0.0, 4.01, 0.5)
    return t, np.stack([speed * t, np.zeros_like(t), np.zeros_like(t)], 1)


def arc_plan(speed: float, radius: float):
    t = np.arange(0.0, 4.01, 0.5)
    a = speed * t / radius
    return t, np.stack([radius * np.sin(a), radius * (1 - np.cos(a)), a], 1)


def ttc_of(plan, speed: float, other_xy, other_yaw=0.0, multi=False, other_size=(5.0, 2.0)):
    """TTC of one step at the origin, heading +x, with a stationary road user (its box the same at
    every step), the ego on `plan` (times, poses)."""
    t, poses = plan
    ego = np.array([[0.0, 0.0, 0.0]])
    fut = np.array([[M.pose_along_plan(ego[0], t, poses, 0.0, h * DT) for h in M.TTC_HORIZON_STEPS]])
    other = np.array([[7, other_xy[0], other_xy[1], other_yaw, *other_size]])
    return M.ttc_score(ego, np.array([speed]), fut, [other], np.array([multi]), EGO)[0]


def test_ttc_bound_on_a_road_user_ahead_either_side_of_the_margin():
    # 15 m/s for 0.9 s carries the front bumper from 2.5 m to 16.0 m: a stopped car whose rear
    # is 5 cm short of that is a violation, 5 cm beyond it is not.
    assert ttc_of(straight_plan(15.0), 15.0, (16.0 - 0.05 + 2.5, 0.0)) == 0.0
    assert ttc_of(straight_plan(15.0), 15.0, (16.0 + 0.05 + 2.5, 0.0)) == 1.0


def test_ttc_follows_the_planned_path_not_the_heading():
    # A car stopped straight ahead, its rear 8 m from the ego's front: the heading projection at
    # 10 m/s reaches it within 0.9 s, the plan that curves left (radius 15 m) passes it.
    other = (13.0, -0.2)
    assert ttc_of(straight_plan(10.0), 10.0, other) == 0.0
    assert ttc_of(arc_plan(10.0, 15.0), 10.0, other) == 1.0


def test_ttc_ignores_a_stopped_ego_and_road_users_behind():
    ahead = (9.0, 0.0)
    assert ttc_of(straight_plan(15.0), M.TTC_STOPPED_SPEED - 1e-3, ahead) == 1.0
    assert ttc_of(straight_plan(15.0), M.TTC_STOPPED_SPEED + 1e-3, ahead) == 0.0
    assert ttc_of(straight_plan(0.0), 15.0, (-5.0, 0.0)) == 1.0  # touching from behind


def test_ttc_beside_the_ego_counts_only_off_its_lane():
    # A car alongside (62° off the heading: neither ahead nor behind), its box touching the ego's:
    # no violation while the ego keeps its lane, a violation in multiple lanes.
    side = (1.0, 1.9)
    assert ttc_of(straight_plan(10.0), 10.0, side, multi=False) == 1.0
    assert ttc_of(straight_plan(10.0), 10.0, side, multi=True) == 0.0


def test_ttc_uses_each_road_user_where_it_will_be():
    # A car crossing from the left reaches the ego's lane 0.6 s from now, 9 m ahead: at 15 m/s
    # the ego is there then. Seen at its present box alone, it is no conflict.
    t, poses = straight_plan(15.0)
    ego = np.array([[0.0, 0.0, 0.0]] * 10)
    fut = np.array([[M.pose_along_plan(e, t, poses, 0.1 * k, h * DT) for h in M.TTC_HORIZON_STEPS]
                    for k, e in enumerate(ego)])
    cross = [np.array([[3, 11.0, 8.0 - 8.0 / 6 * k, -math.pi / 2, 5.0, 2.0]]) for k in range(10)]
    frozen = [cross[0]] * 10
    multi = np.zeros(10, bool)
    assert M.ttc_score(ego, np.full(10, 15.0), fut, cross, multi, EGO) == (0.0, 0)
    assert M.ttc_score(ego, np.full(10, 15.0), fut, frozen, multi, EGO) == (1.0, None)


def test_collision_classes_and_fault():
    ego = np.array([0.0, 0.0, 0.0, 5.0, 2.0])
    front = M.collision_type(ego, 10.0, np.array([4.9, 0.0, 0.0, 5.0, 2.0]), 5.0)
    rear = M.collision_type(ego, 10.0, np.array([-4.9, 0.0, 0.0, 5.0, 2.0]), 15.0)
    side = M.collision_type(ego, 10.0, np.array([0.5, 1.9, 0.0, 3.0, 2.0]), 10.0)
    assert (front, rear, side) == ("active_front", "active_rear", "active_lateral")
    # Stopped thresholds 0.05 m/s, either side.
    other = np.array([4.9, 0.0, 0.0, 5.0, 2.0])
    assert M.collision_type(ego, M.STOPPED_SPEED - 1e-3, other, 5.0) == "stopped_ego"
    assert M.collision_type(ego, M.STOPPED_SPEED + 1e-3, other, 5.0) == "active_front"
    assert M.collision_type(ego, 10.0, other, M.STOPPED_SPEED - 1e-3) == "stopped_track"
    # Behind is beyond 150° off the heading (from the ego's centre to the other's).
    for deg, kind in ((149.0, "active_lateral"), (151.0, "active_rear")):
        a = math.radians(deg)
        o = np.array([3.0 * math.cos(a), 3.0 * math.sin(a), 0.0, 5.0, 2.0])
        assert M.collision_type(ego, 10.0, o, 10.0) == kind, deg
    assert M.at_fault("active_front", False) and M.at_fault("stopped_track", False)
    assert not M.at_fault("active_rear", True) and not M.at_fault("stopped_ego", True)
    assert M.at_fault("active_lateral", True) and not M.at_fault("active_lateral", False)


def test_multiple_lanes_as_navsim():
    tubes = M.LaneTubes([np.array([[0.0, 0.0], [100.0, 0.0]]), np.array([[0.0, -4.0], [100.0, -4.0]])], [4.0, 4.0])
    corners = lambda y: M.box_corners(50.0, y, 0.0, 5.0, 2.0)
    assert not M.in_multiple_lanes(tubes.containment(corners(0.0)))  # inside lane 0
    assert M.in_multiple_lanes(tubes.containment(corners(-2.0)))  # across the divider
    assert not M.in_multiple_lanes(tubes.containment(corners(2.0)))  # half off the road: one lane only


def test_boxes_overlap_matches_geometry():
    a = np.array([0.0, 0.0, 0.3, 4.0, 2.0])
    b = np.array([[3.0, 0.0, 0.0, 4.0, 2.0], [10.0, 0.0, 0.0, 4.0, 2.0], [0.0, 2.6, math.pi / 2, 4.0, 2.0]])
    assert M.boxes_overlap(a, b).tolist() == [True, False, True]


def test_aggregate_skips_missing_values():
    agg = M.aggregate([{"pdms": 1.0, "nc": 1.0}, {"pdms": float("nan"), "nc": 0.0}])
    assert agg["episodes"] == 2 and agg["pdms"] == 1.0 and agg["nc"] == 0.5


def _straight_plan(t0, x0, y0, v=10.0, lateral=0.0, steps=8, dt=0.5):
    """A plan made at t0 from (x0, y0), along +x at v, ending `lateral` m to the left at 4 s
    (the offset growing linearly with time)."""
    times = np.arange(steps + 1) * dt
    frac = times / times[-1]
    poses = np.stack([x0 + v * times, y0 + lateral * frac, np.zeros_like(times)], 1)
    return (t0, times, poses)


def test_plan_change_is_zero_for_plans_that_agree():
    # The ego follows the plan exactly: each new plan continues the old one.
    plans = [_straight_plan(0.5 * i, 5.0 * i, 0.0) for i in range(6)]
    pc = M.plan_change(plans)
    assert pc is not None and set(pc) == {"1s", "1s_lateral", "2s", "2s_lateral"}
    assert all(abs(v) < 1e-9 for v in pc.values())


def test_plan_change_measures_a_flip_across_the_previous_plan():
    # Plans alternate between ending 4 m left and 4 m right; the ego stays on the centre line.
    plans = [_straight_plan(0.5 * i, 5.0 * i, 0.0, lateral=4.0 if i % 2 == 0 else -4.0) for i in range(5)]
    pc = M.plan_change(plans)
    # At the new tick + h the old plan (made 0.5 s earlier) is at ±4·(h + 0.5)/4, the new one at ∓4·h/4.
    for h in (1.0, 2.0):
        expect = 4.0 * (h + 0.5) / 4.0 + 4.0 * h / 4.0
        assert pc[f"{h:g}s"] == pytest.approx(expect, abs=1e-4)
        # The old plan drifts 1 m/s sideways at 10 m/s: "across" is normal to that direction.
        assert pc[f"{h:g}s_lateral"] == pytest.approx(expect * math.cos(math.atan2(1.0, 10.0)), abs=1e-4)


def test_plan_change_splits_along_and_across():
    # The new plan is slower (8 m/s against 10) and does not turn: the change is along the road.
    plans = [_straight_plan(0.0, 0.0, 0.0), _straight_plan(0.5, 5.0, 0.0, v=8.0)]
    pc = M.plan_change(plans)
    assert pc["1s"] == pytest.approx(2.0, abs=1e-6)  # old plan at 15 m, new at 13 m
    assert pc["1s_lateral"] == pytest.approx(0.0, abs=1e-6)
    assert pc["2s"] == pytest.approx(4.0, abs=1e-6)


def test_plan_change_needs_two_plans_that_overlap():
    assert M.plan_change([]) is None
    assert M.plan_change([_straight_plan(0.0, 0.0, 0.0)]) is None
    # A second plan made after the first one ends: no time both plans cover.
    assert M.plan_change([_straight_plan(0.0, 0.0, 0.0), _straight_plan(5.0, 50.0, 0.0)]) is None
