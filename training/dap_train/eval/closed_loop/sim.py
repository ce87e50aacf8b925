"""One closed-loop episode: a scenario of dap_train.data.scenarios, the ego driven by a planner.

The simulation runs at 10 Hz as in the data generator. The ego is the expert (highway-env's
IDM/MOBIL vehicle of the scenario) until the planner has H history frames, i.e. for the 1 s
warm-up plus (H − 1) log steps; from then on, at 2 Hz, the planner gets the ego history, the
BEV rasters (rendered exactly as the data generator renders them) and the route command, and
returns T poses; between replans a path-following steering controller (curvature feed-forward
with lateral and heading feedback) and a speed controller track the latest plan. The `expert`
planner keeps highway-env's IDM/MOBIL driving throughout and gives the reference progress of EP.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Obstacle
from scipy.interpolate import CubicSpline

from dap_train.config import RasterSpec
from dap_train.data.command import route_command
from dap_train.data.episode import WARMUP_S
from dap_train.data.raster import MapLayers, render_layers
from dap_train.data.scenarios import LOG_HZ, SIM_HZ, make_episode
from dap_train.data.world import CURVE_STEP_M, extract_lanes, mirror_xy, painted_lines, pose_of, snapshot
from dap_train.eval.closed_loop import metrics as M

# Tracker (curvature feed-forward with lateral and heading feedback, and a speed controller).
# Every closed-loop row records the tracker's id; docs/CLOSED_LOOP.md describes each.
PURE_PURSUIT = "pure-pursuit"  # the tracker before TRACKER (rows recorded without the field)
TRACKER = "curvature-feedback-1"
TRACKERS = {
    PURE_PURSUIT: "pure pursuit (look-ahead max(4 m, 0.8 s × speed)) and a speed controller",
    TRACKER: "curvature feed-forward with lateral and heading feedback and a speed controller",
}
TRACK_OMEGA = 1.5  # rad/s, natural frequency of the lateral error
TRACK_ZETA = 1.0  # damping of the lateral error
FEEDBACK_MIN_SPEED = 4.0  # m/s, the speed below which the feedback gains stop growing
FF_WINDOW_S, FF_WINDOW_MIN_M = 0.3, 1.5  # the feed-forward curvature's preview window
PATH_STEP_M = 0.25  # the smoothed path's sampling
PATH_EXTEND_M = 50.0  # the path goes on straight beyond the plan's last point
MIN_POINT_GAP_M = 0.05  # plan points closer than this to the previous one are dropped
MIN_PATH_M = 0.5  # a plan shorter than this does not steer
SPEED_GAIN = 2.0  # 1/s, on the speed error
SPEED_PREVIEW_S = 0.2
ACCEL_LIMITS = (-8.0, 6.0)  # m/s², what the tracker may command


@dataclass
class Observation:
    """What a planner sees at a 2 Hz tick. Poses are in the data's world frame (x, y, yaw)."""

    t: float  # simulation time (the session clock of PlanStream)
    ego_history: np.ndarray  # [H, 5] x, y, yaw, speed, acceleration, oldest first
    bev_history: list  # H uint8 [C, h, w] rasters (empty when the planner needs none)
    command: int
    family: str
    seed: int
    world: object = None  # the running episode (scripted planners look at the road)


@dataclass
class Plan:
    """T future poses in the ego frame at the tick: times, x, y, yaw, speed."""

    t: np.ndarray
    xyyaw: np.ndarray  # [T, 3]
    speed: np.ndarray  # [T]
    extra: dict = field(default_factory=dict)


class Planner:
    """Interface. `native` planners drive the highway-env vehicle themselves (no tracking)."""

    label = "planner"
    native = False
    needs_raster = False

    def begin(self, episode_id: str) -> None:
        pass

    def plan(self, obs: Observation) -> Plan:
        raise NotImplementedError

    def end(self) -> None:
        pass

    def close(self) -> None:
        pass


# ---------------------------------------------------------------------------------------------
# Route


def route_polyline(network, route: list, lane_id: int) -> np.ndarray:
    """The route's centre line in the data's world frame: the first road on `lane_id`, each
    later road on the lane the route names, or else on the lane that starts nearest to where
    the previous one ended (so that the line does not jump across lanes where roads meet)."""
    pts = []
    for k, (_from, _to, i) in enumerate(route):
        n = len(network.graph[_from][_to])
        if k == 0:
            lane_id = min(i if i is not None else lane_id, n - 1)
        elif i is not None:
            lane_id = min(i, n - 1)
        else:
            end = pts[-1][-1]
            starts = [mirror_xy(network.get_lane((_from, _to, j)).position(0.0, 0.0)) for j in range(n)]
            lane_id = int(np.argmin([np.hypot(*(s - end)) for s in starts]))
        lane = network.get_lane((_from, _to, lane_id))
        length = float(lane.length)
        if type(lane) is StraightLane:
            s = np.array([0.0, length])
        else:
            s = np.linspace(0.0, length, max(2, int(math.ceil(length / CURVE_STEP_M)) + 1))
        q = mirror_xy(np.array([lane.position(si, 0.0) for si in s]))
        if pts and np.hypot(*(q[0] - pts[-1][-1])) < 1e-6:
            q = q[1:]
        pts.append(q)
    return np.concatenate(pts)


def trim_route(ego) -> None:
    """Drops the roads of the route that the ego has left behind (highway-env's IDM does it in
    its own next_lane; a tracked ego has to do it itself)."""
    road_now = ego.lane_index[:2]
    for k, r in enumerate(ego.route):
        if r[:2] == road_now:
            if k:
                del ego.route[:k]
            return


# ---------------------------------------------------------------------------------------------
# Tracker


class Tracker:
    """Tracks a plan in highway-env's kinematic bicycle model (yaw rate = v·sin β / (L/2),
    β = atan(tan δ / 2), the position moving along heading + β).

    Path: the plan's points (the ego's pose first) joined by a cubic spline in chord length,
    sampled every PATH_STEP_M. Steering: the path's mean curvature just ahead of the ego's
    projection (feed-forward) plus linear feedback on the lateral and heading errors, with the heading
    taken as the direction of travel (heading + β, β at the feed-forward curvature):
        κ = κ_path − k_y·e_y − k_ψ·sin e_ψ,  k_y = ω²/v²,  k_ψ = 2ζω/v  (v ≥ FEEDBACK_MIN_SPEED),
    a second-order lateral error dynamics of natural frequency ω and damping ζ. Speed: the
    plan's speed profile, previewed, plus proportional feedback."""

    def __init__(self, length: float):
        self.length = length
        self.path = None

    def set_plan(self, t0: float, pose0, speed0: float, plan: Plan) -> None:
        x0, y0, yaw0 = pose0
        c, s = math.cos(yaw0), math.sin(yaw0)
        px = x0 + c * plan.xyyaw[:, 0] - s * plan.xyyaw[:, 1]
        py = y0 + s * plan.xyyaw[:, 0] + c * plan.xyyaw[:, 1]
        self.path = np.concatenate([[[x0, y0]], np.stack([px, py], 1)])
        self.times = np.concatenate([[0.0], plan.t])
        self.speeds = np.concatenate([[speed0], np.maximum(plan.speed, 0.0)])
        self.t0 = t0
        self.dense, self.dense_s, self.dense_yaw, self.dense_kappa = smooth_path(self.path)

    def control(self, t: float, x: float, y: float, yaw: float, v: float, dt: float) -> tuple[float, float]:
        """(steering, acceleration) in our frame (highway-env's is mirrored: the caller flips the
        steering's sign)."""
        tau = t - self.t0
        v_ref = float(np.interp(tau + SPEED_PREVIEW_S, self.times, self.speeds))
        v_next = float(np.interp(tau + SPEED_PREVIEW_S + dt, self.times, self.speeds))
        a = (v_next - v_ref) / dt + SPEED_GAIN * (v_ref - v)
        a = float(np.clip(a, *ACCEL_LIMITS))
        a = max(a, -v / dt)  # no reversing
        if self.dense is None:  # a plan that does not move: hold the wheel straight
            return 0.0, a
        q, qs = self.dense, self.dense_s
        s_e = M.project_on_polyline(q, (x, y))
        k = int(np.clip(np.searchsorted(qs, s_e) - 1, 0, len(qs) - 2))
        u = (s_e - qs[k]) / max(qs[k + 1] - qs[k], 1e-9)
        ref = q[k] + u * (q[k + 1] - q[k])
        # The simulator moves the ego along its heading at the step's start (explicit Euler): the
        # heading is compared with the path's half a step ahead, where that move is aimed.
        yaw_ref = float(np.interp(s_e + 0.5 * max(v, 0.0) * dt, qs, self.dense_yaw))
        # Feed-forward: the path's mean curvature over the next FF_WINDOW_S of travel (at least
        # FF_WINDOW_MIN_M), so that a kink where the plan leaves the ego is not steered at once.
        w = np.linspace(s_e, s_e + max(FF_WINDOW_MIN_M, FF_WINDOW_S * max(v, 0.0)), 9)
        kappa_ff = float(np.interp(w, qs, self.dense_kappa).mean())
        # Signed lateral error (left of the path positive) and the travel direction's error.
        e_y = -math.sin(yaw_ref) * (x - ref[0]) + math.cos(yaw_ref) * (y - ref[1])
        # The direction of travel is heading + β; β taken at the feed-forward curvature (taking it
        # at the last command would close a loop through β, which the bicycle moves at once).
        travel = yaw + math.asin(float(np.clip(kappa_ff * self.length / 2.0, -0.99, 0.99)))
        e_psi = math.atan2(math.sin(travel - yaw_ref), math.cos(travel - yaw_ref))
        vf = max(v, FEEDBACK_MIN_SPEED)
        kappa = kappa_ff - (TRACK_OMEGA ** 2 / vf ** 2) * e_y - (2.0 * TRACK_ZETA * TRACK_OMEGA / vf) * math.sin(e_psi)
        sb = float(np.clip(kappa * self.length / 2.0, -0.99, 0.99))
        steer = math.atan(2.0 * math.tan(math.asin(sb)))
        steer = float(np.clip(steer, -ControlledVehicle.MAX_STEERING_ANGLE, ControlledVehicle.MAX_STEERING_ANGLE))
        return steer, a


def smooth_path(path: np.ndarray):
    """The plan's points joined by a not-a-knot cubic spline in chord length (points closer than
    MIN_POINT_GAP_M to the previous one dropped), sampled every PATH_STEP_M and extended
    straight by PATH_EXTEND_M: (points [n, 2], arc length [n], direction [n] (unwrapped),
    curvature [n]).
    None for a path shorter than MIN_PATH_M (the tracker then holds the wheel straight)."""
    keep = [0]
    for i in range(1, len(path)):
        if np.hypot(*(path[i] - path[keep[-1]])) >= MIN_POINT_GAP_M:
            keep.append(i)
    p = path[keep]
    if len(p) < 2:
        return None, None, None, None
    chord = M.polyline_arclength(p)
    if chord[-1] < MIN_PATH_M:
        return None, None, None, None
    n = max(int(math.ceil(chord[-1] / PATH_STEP_M)), 2)
    u = np.linspace(0.0, chord[-1], n + 1)
    # Not-a-knot ends (natural ones would straighten the path where the ego is); through two
    # points this is the straight segment, through three the parabola.
    sp = CubicSpline(chord, p)
    q, d1, d2 = sp(u), sp(u, 1), sp(u, 2)
    yaw = np.unwrap(np.arctan2(d1[:, 1], d1[:, 0]))  # continuous, for interpolation
    kappa = (d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / np.maximum(np.hypot(*d1.T), 1e-6) ** 3
    end = q[-1] + PATH_EXTEND_M * np.array([math.cos(yaw[-1]), math.sin(yaw[-1])])
    q = np.concatenate([q, end[None]])
    yaw = np.concatenate([yaw, yaw[-1:]])
    kappa = np.concatenate([kappa, [0.0]])
    return q, M.polyline_arclength(q), yaw, kappa


# ---------------------------------------------------------------------------------------------
# Plans in the world frame (for TTC)


def plan_world_poses(pose0, plan: Plan) -> np.ndarray:
    """[T + 1, 3] world poses of a plan made at pose0: pose0 itself, then the planned poses."""
    x0, y0, yaw0 = pose0
    c, s = math.cos(yaw0), math.sin(yaw0)
    px = x0 + c * plan.xyyaw[:, 0] - s * plan.xyyaw[:, 1]
    py = y0 + s * plan.xyyaw[:, 0] + c * plan.xyyaw[:, 1]
    return np.concatenate([[[x0, y0, yaw0]], np.stack([px, py, yaw0 + plan.xyyaw[:, 2]], 1)])


def plan_at(plans: list, t: float) -> int:
    """Index of the plan in force at time t (the latest made at or before t), -1 before the first."""
    k = -1
    for i, (t0, _, _) in enumerate(plans):
        if t0 <= t + 1e-9:
            k = i
    return k


def ego_future(st: np.ndarray, plans: list, in_force: list, dt: float,
               horizon_steps=M.TTC_HORIZON_STEPS) -> np.ndarray:
    """[K, H, 3] the ego's pose each TTC horizon on from each executed state [K, 6] (t, x, y, yaw,
    speed, acc): along the plan in force (M.pose_along_plan); without a plan (the native expert),
    its own executed future, carried on at its last speed and heading past the episode's end."""
    K = len(st)
    out = np.zeros((K, len(horizon_steps), 3))
    for k in range(K):
        for hi, h in enumerate(horizon_steps):
            i = in_force[k]
            if i >= 0:
                t0, times, poses = plans[i]
                out[k, hi] = M.pose_along_plan(st[k, 1:4], times, poses, st[k, 0] - t0, h * dt)
            else:
                j = k + h
                if j < K:
                    out[k, hi] = st[j, 1:4]
                else:
                    x, y, yaw, v = st[-1, 1], st[-1, 2], st[-1, 3], st[-1, 4]
                    d = v * (j - K + 1) * dt
                    out[k, hi] = (x + d * math.cos(yaw), y + d * math.sin(yaw), yaw)
    return out


# ---------------------------------------------------------------------------------------------
# Episode


@dataclass
class World:
    episode: object
    road: object
    ego: object
    layers: MapLayers


def _other_of_collision(road, ego, dt: float):
    """The road user the ego collided with: the nearest one highway-env marked crashed or hit,
    or else (a collision highway-env resolved by pushing the ego back, as against an
    obstacle) the nearest whose box touches the ego's grown by its travel in one step."""
    ex, ey, eyaw = pose_of(ego)
    grow = 1.0 + abs(float(ego.speed)) * dt
    grown = np.array([ex, ey, eyaw, float(ego.LENGTH) + 2 * grow, float(ego.WIDTH) + 2 * grow])
    best, bd, touching = None, float("inf"), []
    users = [v for v in list(road.vehicles) + list(road.objects) if v is not ego]
    for v in users:
        x, y, yaw = pose_of(v)
        d = math.hypot(x - ex, y - ey)
        if getattr(v, "crashed", False) or getattr(v, "hit", False):
            if d < bd:
                best, bd = v, d
        elif M.boxes_overlap(grown, np.array([[x, y, yaw, float(v.LENGTH), float(v.WIDTH)]]))[0]:
            touching.append((d, v))
    if best is None and touching:
        best = min(touching, key=lambda dv: dv[0])[1]
    return best


def run_episode(planner: Planner, family: str, seed: int, raster: RasterSpec, history_steps: int = 4,
                max_seconds: float | None = None, record_frames: bool = False,
                reference_progress_m: float | None = None, profile: str = "v1", on_log=None) -> dict:
    """Runs one episode; returns its per-episode record (metrics and what they came from).

    `profile` is the scenario's traffic profile (data.scenarios). `on_log(t, world, counter,
    driving)`, when given, is called at every 2 Hz log tick before the planner plans (`driving`:
    the planner has taken over), with the episode's agent-id counter (data.world.snapshot), e.g.
    to record the visited states and ask the expert what it would do there (train.dagger)."""
    wall0 = time.perf_counter()
    ep = make_episode(family, seed, profile)
    road, ego = ep.env.road, ep.ego
    lanes = extract_lanes(road.network)
    layers = MapLayers([ln.centre for ln in lanes], [ln.width for ln in lanes], painted_lines(lanes))
    tubes = M.LaneTubes([ln.centre for ln in lanes], [ln.width for ln in lanes])
    world = World(ep, road, ego, layers)
    ego_box = (float(ego.LENGTH), float(ego.WIDTH))
    per_log = SIM_HZ // LOG_HZ
    dt = 1.0 / SIM_HZ
    warm = int(round(WARMUP_S * SIM_HZ))
    takeover = warm + (history_steps - 1) * per_log
    duration = ep.duration_s if max_seconds is None else min(ep.duration_s, max_seconds)
    total = takeover + int(round(duration * SIM_HZ))
    counter = [0]
    tracker = Tracker(float(ego.LENGTH))
    control = {"steering": 0.0, "acceleration": 0.0}

    if not planner.native:
        def act(action=None, _ego=ego):
            if _ego.crashed:
                return
            trim_route(_ego)
            Vehicle.act(_ego, dict(control))

    history: list[np.ndarray] = []
    rasters: list[np.ndarray] = []
    route = None
    states = []  # [t, x, y, yaw, speed, accel] from the takeover on
    corners_ok, multi_or_off, others_at = [], [], []
    plans = []  # (t0, times, world poses) of each plan
    progress_s = []
    latencies = []
    frames = []
    end = "time_limit"
    collision = None
    episode_id = f"{family}-cl-s{seed}"
    planner.begin(episode_id)
    try:
        for k in range(total + 1):
            t = k * dt
            x, y, yaw = pose_of(ego)
            if k >= warm and (k - warm) % per_log == 0:
                acc = float(ego.action.get("acceleration", 0.0)) if isinstance(ego.action, dict) else 0.0
                history.append(np.array([x, y, yaw, max(float(ego.speed), 0.0), acc]))
                history = history[-history_steps:]
                if planner.needs_raster:
                    boxes = snapshot(road, ego, counter)[:, 2:7]
                    rasters.append(render_layers(raster, (x, y, yaw), layers, boxes, ego_box))
                    rasters = rasters[-history_steps:]
                if on_log is not None:
                    on_log(t, world, counter, k >= takeover)
            if k >= takeover:
                if k == takeover:
                    route = route_polyline(road.network, list(ego.route or [ego.lane_index]), ego.lane_index[2])
                    if not planner.native:
                        ego.act = act
                # Metrics on the state at step k.
                spd = max(float(ego.speed), 0.0)
                acc = float(ego.action.get("acceleration", 0.0)) if isinstance(ego.action, dict) else 0.0
                states.append((t, x, y, yaw, spd, acc))
                corners = M.box_corners(x, y, yaw, ego_box[0], ego_box[1])
                lay = (layers.tube_a, layers.tube_b, layers.tube_hw, layers.joint, layers.joint_hw)
                corners_ok.append(bool(M.points_on_drivable(corners, *lay, margin=M.DAC_MARGIN_M).all()))
                multi_or_off.append(not corners_ok[-1] or M.in_multiple_lanes(tubes.containment(corners)))
                centre_on = bool(M.points_on_drivable(np.array([[x, y]]), *lay)[0])
                others = snapshot(road, ego, counter)
                others_at.append(others[:, [0, 2, 3, 4, 5, 6]])
                progress_s.append(M.project_on_polyline(route, (x, y), progress_s[-1] if progress_s else None))
                if ego.crashed:
                    other = _other_of_collision(road, ego, dt)
                    if other is not None:
                        ox, oy, oyaw = pose_of(other)
                        kind = M.collision_type(np.array([x, y, yaw, ego_box[0], ego_box[1]]), spd,
                                                np.array([ox, oy, oyaw, other.LENGTH, other.WIDTH]),
                                                max(float(getattr(other, "speed", 0.0)), 0.0))
                        okind = "obstacle" if isinstance(other, Obstacle) else "vehicle"
                    else:
                        kind, okind = "active_front", "unknown"
                    fault = M.at_fault(kind, multi_or_off[-1])
                    collision = {"t": round(t, 2), "kind": kind, "other": okind, "at_fault": fault}
                    end = "collision"
                    break
                if not centre_on:
                    end = "off_road"
                    break
                if ep.finished():
                    end = "finished"
                    break
                if k == total:
                    break
                if not planner.native and (k - takeover) % per_log == 0:
                    cmd, _, _ = route_command(ego)
                    obs = Observation(t=round(t, 6), ego_history=np.stack(history), bev_history=list(rasters),
                                      command=int(cmd), family=family, seed=seed, world=world)
                    t_req = time.perf_counter()
                    p = planner.plan(obs)
                    latencies.append(time.perf_counter() - t_req)
                    tracker.set_plan(t, (x, y, yaw), spd, p)
                    plans.append((t, tracker.times, plan_world_poses((x, y, yaw), p)))
                    if record_frames:
                        frames.append({"t": round(t, 2), "ego": [x, y, yaw, spd], "plan": tracker.path.tolist(),
                                       "raster": rasters[-1] if rasters else None, "extra": p.extra})
                if not planner.native:
                    st, a = tracker.control(t, x, y, yaw, spd, dt)
                    # highway-env's frame is the mirror image of ours: its steering turns the other way.
                    control["steering"], control["acceleration"] = -st, a
            if k % per_log == 0:
                ep.hook(t)
            road.act()
            road.step(dt)
    finally:
        planner.end()
        ep.env.close()

    st = np.array(states, np.float64).reshape(-1, 6)
    progress = float(progress_s[-1] - progress_s[0]) if progress_s else 0.0
    nc = 1.0
    if collision and collision["at_fault"]:
        nc = 0.5 if collision["other"] == "obstacle" else 0.0
    dac = M.drivable_compliance(corners_ok) if end != "off_road" else 0.0
    future = ego_future(st, plans, [plan_at(plans, t) for t in st[:, 0]], dt)
    ttc, ttc_step = M.ttc_score(st[:, 1:4], st[:, 4], future, others_at, np.array(multi_or_off), ego_box)
    c, ext = M.comfort(dt, st[:, 4], st[:, 3], tick_every=per_log)
    ref = progress if planner.native and reference_progress_m is None else reference_progress_m
    ep_score = M.ego_progress(progress, ref)
    completed = end == "finished" or (end == "time_limit" and family == "highway")
    rec = {
        "planner": planner.label, "family": family, "seed": seed, "end": end,
        "sim_s": round(float(st[-1, 0] - st[0, 0]) if len(st) else 0.0, 2), "time_limit_s": duration,
        "collision": float(collision is not None), "at_fault_collision": float(bool(collision and collision["at_fault"])),
        "collision_detail": collision,
        "nc": nc, "dac": dac, "ttc": ttc, "c": c, "comfort": ext,
        "ttc_t": None if ttc_step is None else round(float(st[ttc_step, 0]), 2),
        "progress_m": round(progress, 3), "reference_progress_m": None if ref is None else round(float(ref), 3),
        "ep": ep_score, "pdms": M.pdms(nc, dac, ttc, ep_score, c) if math.isfinite(ep_score) else float("nan"),
        "completed": float(completed), "mean_speed": float(st[:, 4].mean()) if len(st) else 0.0,
        "plans": len(latencies), "plan_change_m": M.plan_change(plans), "plan_latency_ms": round(1e3 * float(np.mean(latencies)), 2) if latencies else None,
        "wall_s": round(time.perf_counter() - wall0, 2),
    }
    if record_frames:
        rec["_frames"] = frames
        rec["_lanes"] = lanes
    return rec
