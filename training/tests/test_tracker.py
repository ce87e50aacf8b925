"""The closed-loop tracker holds a plan's path in highway-env's own bicycle model.

The plans here are exact: 8 poses 0.5 s apart on a known path (a straight road into a ring of
radius 15 m, as at a roundabout's entry), made at every 2 Hz tick from the ego's current
position, as the harness makes them. The ego is highway-env's kinematic `Vehicle`, stepped at
10 Hz with the tracker's commands as `run_episode` gives them (highway-env's frame is our
mirror image)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from highway_env.vehicle.kinematics import Vehicle

from dap_train.eval.closed_loop import metrics as M
from dap_train.eval.closed_loop.sim import Plan, Tracker, smooth_path

RADIUS, STRAIGHT = 15.0, 30.0


def entry_path() -> np.ndarray:
    """A straight 30 m along +x, then a left turn on a circle of radius 15 m (0.95 of it)."""
    straight = np.stack([np.linspace(-STRAIGHT, 0.0, 121), np.zeros(121)], 1)
    a = np.linspace(0.0, 1.9 * math.pi, 1800)[1:]
    ring = np.stack([RADIUS * np.sin(a), RADIUS * (1.0 - np.cos(a))], 1)
    return np.concatenate([straight, ring])


def ego_frame(pose, pts: np.ndarray) -> np.ndarray:
    x0, y0, yaw0 = pose
    c, s = math.cos(yaw0), math.sin(yaw0)
    d = pts - np.array([x0, y0])
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1)


def drive(speed: float, seconds: float) -> np.ndarray:
    """Drives the entry path at a constant speed; returns the ego's distance from it at 10 Hz."""
    path = entry_path()
    arc = M.polyline_arclength(path)
    veh = Vehicle(None, np.array([-STRAIGHT, 0.0]), heading=0.0, speed=speed)
    tracker = Tracker(float(veh.LENGTH))
    t_plan = 0.5 * np.arange(1, 9)
    dt, errors = 0.1, []
    for k in range(int(round(seconds / dt))):
        x, y, yaw = float(veh.position[0]), -float(veh.position[1]), -float(veh.heading)
        s_e = M.project_on_polyline(path, (x, y))
        on = np.array([np.interp(s_e, arc, path[:, 0]), np.interp(s_e, arc, path[:, 1])])
        errors.append(float(np.hypot(*(on - (x, y)))))
        if k % 5 == 0:
            # A 2 Hz replan, as a lane-keeping expert makes it: poses 0.5 s apart along the path
            # from the ego's projection, the ego's offset from the path decaying in 1 s.
            pts = np.stack([np.interp(s_e + speed * t_plan, arc, path[:, j]) for j in (0, 1)], 1)
            ahead = np.stack([np.interp(s_e + speed * t_plan + 0.1, arc, path[:, j]) for j in (0, 1)], 1)
            tang = np.arctan2(ahead[:, 1] - pts[:, 1], ahead[:, 0] - pts[:, 0])
            d = np.array([x, y]) - on
            t0 = np.arctan2(*(np.array([np.interp(s_e + 0.1, arc, path[:, j]) for j in (1, 0)]) - on[::-1]))
            offset = (-math.sin(t0) * d[0] + math.cos(t0) * d[1]) * np.exp(-t_plan / 1.0)
            pts = pts + offset[:, None] * np.stack([-np.sin(tang), np.cos(tang)], 1)
            yaws = tang - yaw
            tracker.set_plan(k * dt, (x, y, yaw), speed,
                             Plan(t_plan, np.column_stack([ego_frame((x, y, yaw), pts), yaws]), np.full(8, speed)))
        steer, _ = tracker.control(k * dt, x, y, yaw, speed, dt)
        veh.act({"steering": -steer, "acceleration": 0.0})
        veh.step(dt)
    return np.array(errors)


@pytest.mark.parametrize("speed", [3.0, 8.0, 11.0])
def test_the_tracker_holds_a_ring_entered_at_speed(speed):
    """At the expert's roundabout speeds the ego stays within 0.4 m of the path, on the straight,
    through the entry and around the ring (a lane is 4 m wide: 2 m leave it). Pure pursuit with a
    look-ahead of max(4 m, 0.8 s × speed) strayed 0.83, 1.59 and 2.03 m here."""
    # Until the plan's 4 s reach the ring's end.
    err = drive(speed, seconds=min((STRAIGHT + 1.9 * math.pi * RADIUS) / speed - 4.5, 20.0))
    assert len(err) > 40
    assert err.max() < 0.4, f"the ego strayed {err.max():.2f} m from the path at {speed} m/s"
    assert np.median(err) < 0.1


def test_the_smoothed_path_has_the_rings_curvature():
    """The spline through points 0.5 s apart at 11 m/s recovers the circle's curvature (1/15 m)."""
    a = (5.5 / RADIUS) * np.arange(9)  # 5.5 m apart on a 15 m circle
    pts = np.stack([RADIUS * np.sin(a), RADIUS * (1.0 - np.cos(a))], 1)[:6]
    q, s, yaw, kappa = smooth_path(pts)
    plan = s <= M.polyline_arclength(pts)[-1] * 0.999  # the spline's part (the straight extension after)
    assert plan.sum() > 100 and not plan[-1]
    # The ends too (the ego is at the first point): within 10% there, 3% between.
    assert np.allclose(kappa[plan], 1.0 / RADIUS, rtol=0.1)
    inner = plan & (s > 5.5) & (s < 22.0)
    assert inner.sum() > 50 and np.allclose(kappa[inner], 1.0 / RADIUS, rtol=0.03)
    assert abs(yaw[0] - a[0]) < 0.05 and abs(yaw[plan][-1] - a[5]) < 0.05
    assert np.allclose(q[0], pts[0]) and kappa[-1] == 0.0 and s[-1] - s[-2] == pytest.approx(50.0)


def test_a_plan_that_does_not_move_holds_the_wheel_straight():
    tracker = Tracker(5.0)
    tracker.set_plan(0.0, (3.0, 4.0, 0.7), 0.0, Plan(0.5 * np.arange(1, 9), np.zeros((8, 3)), np.zeros(8)))
    steer, acc = tracker.control(0.0, 3.0, 4.0, 0.7, 0.0, 0.1)
    assert steer == 0.0 and acc == 0.0
