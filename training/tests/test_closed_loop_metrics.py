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


def smooth_run(n=100, v=15.0):
    t = np.arange(n) * DT
    return t * v, np.zeros(n), np.zeros(n), np.full(n, v)


def test_steady_driving_is_comfortable():
    c, ext = M.comfort(DT, *smooth_run())
    assert c == 1.0 and abs(ext["lon_acc_max"]) < 1e-9 and ext["jerk_abs"] < 1e-9


def test_harsh_jerk_gives_comfort_zero():
    n = 100
    t = np.arange(n) * DT
    # Acceleration flipping between +1.2 and -1.2 m/s² every 0.5 s: within the acceleration
    # bounds, far beyond the 4.13 m/s³ longitudinal jerk bound.
    acc = np.where((t // 0.5) % 2 == 0, 1.2, -1.2)
    v = 15.0 + np.concatenate([[0.0], np.cumsum(acc[:-1] * DT)])
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * DT)])
    c, ext = M.comfort(DT, x, np.zeros(n), np.zeros(n), v)
    assert c == 0.0
    assert ext["lon_jerk_abs"] > M.MAX_ABS_LON_JERK
    assert M.MIN_LON_ACCEL <= ext["lon_acc_min"] and ext["lon_acc_max"] <= M.MAX_LON_ACCEL


def test_hard_braking_gives_comfort_zero():
    n = 60
    v = np.maximum(20.0 - 6.0 * np.arange(n) * DT, 0.0)
    c, ext = M.comfort(DT, np.cumsum(v) * DT, np.zeros(n), np.zeros(n), v)
    assert c == 0.0 and ext["lon_acc_min"] < M.MIN_LON_ACCEL


def test_savgol_derivatives_are_exact_on_a_parabola():
    t = np.arange(30) * DT
    y = 3.0 + 2.0 * t - 0.7 * t ** 2
    assert np.allclose(M.savgol_derivative(y, DT, 1), 2.0 - 1.4 * t, atol=1e-9)
    assert np.allclose(M.savgol_derivative(y, DT, 2), -1.4, atol=1e-9)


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


def test_ttc_sees_a_close_vehicle_ahead_only():
    ego = np.array([0.0, 0.0, 0.0, 5.0, 2.0])
    ahead = np.array([[12.0, 0.0, 0.0, 5.0, 2.0, 0.0]])  # stopped 7 m ahead of the front bumper
    assert M.ttc_violation(ego, 15.0, ahead)  # 15 m/s × 0.6 s closes the gap
    assert not M.ttc_violation(ego, 5.0, ahead)  # 4.5 m in 0.9 s does not
    assert not M.ttc_violation(ego, 0.0, ahead)  # a stopped ego is never at fault
    behind = np.array([[-8.0, 0.0, 0.0, 5.0, 2.0, 30.0]])  # closing fast from behind
    assert not M.ttc_violation(ego, 15.0, behind)
    side = np.array([[12.0, 4.0, 0.0, 5.0, 2.0, 15.0]])  # the next lane, same speed
    assert not M.ttc_violation(ego, 15.0, side)


def test_collision_classes_and_fault():
    ego = np.array([0.0, 0.0, 0.0, 5.0, 2.0])
    front = M.collision_type(ego, 10.0, np.array([4.9, 0.0, 0.0, 5.0, 2.0]), 5.0)
    rear = M.collision_type(ego, 10.0, np.array([-4.9, 0.0, 0.0, 5.0, 2.0]), 15.0)
    side = M.collision_type(ego, 10.0, np.array([0.5, 1.9, 0.0, 3.0, 2.0]), 10.0)
    assert (front, rear, side) == ("active_front", "active_rear", "active_lateral")
    assert M.collision_type(ego, 0.0, np.array([4.9, 0.0, 0.0, 5.0, 2.0]), 5.0) == "stopped_ego"
    assert M.collision_type(ego, 10.0, np.array([4.9, 0.0, 0.0, 5.0, 2.0]), 0.0) == "stopped_track"
    assert M.at_fault("active_front", True) and M.at_fault("stopped_track", True)
    assert not M.at_fault("active_rear", False) and not M.at_fault("stopped_ego", False)
    assert M.at_fault("active_lateral", False) and not M.at_fault("active_lateral", True)


def test_boxes_overlap_matches_geometry():
    a = np.array([0.0, 0.0, 0.3, 4.0, 2.0])
    b = np.array([[3.0, 0.0, 0.0, 4.0, 2.0], [10.0, 0.0, 0.0, 4.0, 2.0], [0.0, 2.6, math.pi / 2, 4.0, 2.0]])
    assert M.boxes_overlap(a, b).tolist() == [True, False, True]


def test_aggregate_skips_missing_values():
    agg = M.aggregate([{"pdms": 1.0, "nc": 1.0}, {"pdms": float("nan"), "nc": 0.0}])
    assert agg["episodes"] == 2 and agg["pdms"] == 1.0 and agg["nc"] == 0.5
