"""The tracked baselines of the closed-loop comparison: the expert's own plan is what the expert
then drives, and constant speed along the lane stays on the lane's centre line."""
import math

import numpy as np

from dap_train.data.scenarios import LOG_HZ, SIM_HZ, make_episode
from dap_train.data.world import mirror_xy, pose_of
from dap_train.eval.closed_loop.planners import LaneConstantVelocity, TrackedExpert
from dap_train.eval.closed_loop.sim import Observation, World

DT = 1.0 / SIM_HZ
PER_LOG = SIM_HZ // LOG_HZ


def advance(ep, steps: int, t0: float = 0.0) -> float:
    road = ep.env.road
    t = t0
    for k in range(steps):
        if round(t / DT) % PER_LOG == 0:
            ep.hook(t)
        road.act()
        road.step(DT)
        t += DT
    return t


def observe(ep, t: float) -> Observation:
    ego = ep.ego
    x, y, yaw = pose_of(ego)
    hist = np.array([[x, y, yaw, float(ego.speed), 0.0]])
    return Observation(t=t, ego_history=hist, bev_history=[], command=0, family=ep.family, seed=ep.seed,
                       world=World(ep, ep.env.road, ego, None))


def in_ego_frame(pose0, pts):
    x0, y0, yaw0 = pose0
    c, s = math.cos(yaw0), math.sin(yaw0)
    d = np.asarray(pts) - [x0, y0]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1)


def test_the_experts_plan_is_what_the_expert_then_drives():
    for family, seed in (("highway", 30_000_004), ("roundabout", 30_000_005)):
        ep = make_episode(family, seed)
        try:
            t = advance(ep, 25)
            obs = observe(ep, t)
            plan = TrackedExpert().plan(obs)
            # The original road is untouched by the look-ahead, and the expert drives on natively.
            assert pose_of(ep.ego) == tuple(obs.ego_history[-1, :3])
            driven, speeds = [], []
            for _ in range(8):
                t = advance(ep, PER_LOG, t)
                driven.append(pose_of(ep.ego)[:2])
                speeds.append(float(ep.ego.speed))
        finally:
            ep.env.close()
        got = in_ego_frame(obs.ego_history[-1, :3], driven)
        err = np.hypot(*(plan.xyyaw[:, :2] - got).T)
        # Road users beyond the copy's 120 m, and the scenario's spawns, are all that differ.
        assert err.max() < 0.5, (family, err.round(3))
        assert np.abs(plan.speed - speeds).max() < 0.5, family
        assert plan.xyyaw[-1, 0] > 10.0, family  # it drives on


def test_constant_speed_along_the_lane_follows_the_centre_line():
    ep = make_episode("roundabout", 30_000_006)
    try:
        t = advance(ep, 25)
        obs = observe(ep, t)
        plan = LaneConstantVelocity().plan(obs)
        net = ep.env.road.network
        x0, y0, yaw0 = obs.ego_history[-1, :3]
        c, s = math.cos(yaw0), math.sin(yaw0)
        world = np.stack([x0 + c * plan.xyyaw[:, 0] - s * plan.xyyaw[:, 1],
                          y0 + s * plan.xyyaw[:, 0] + c * plan.xyyaw[:, 1]], 1)
        for p in world:
            hw = mirror_xy(p)  # back to highway-env's frame
            lane = net.get_lane(net.get_closest_lane_index(hw))
            _, lat = lane.local_coordinates(hw)
            assert abs(lat) < 0.3, (p, lat)
        steps = np.hypot(*np.diff(np.concatenate([[[0.0, 0.0]], plan.xyyaw[:, :2]]), axis=0).T)
        v = float(obs.ego_history[-1, 3])
        # Chords of a curve are a little shorter than the arc driven at the current speed.
        assert np.all(steps <= v * 0.5 + 1e-6) and np.all(steps > 0.9 * v * 0.5)
        assert np.allclose(plan.speed, v)
    finally:
        ep.env.close()
