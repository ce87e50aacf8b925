"""PDMS-style closed-loop metrics: NAVSIM v1's PDM score (pdm_scorer.py,
pdm_comfort_metrics.py) applied to highway-env episodes.

Every function here is pure (numpy arrays in, numbers out) so that the definitions can be
tested on hand-built trajectories; `docs/CLOSED_LOOP.md` states them and every departure from
NAVSIM with its reason.

Per episode, from the executed 10 Hz ego states:
- NC: 1, or 0 after an at-fault collision with a vehicle (0.5 with a static obstacle); the
  collision classes and the fault rule are NAVSIM's;
- DAC: 1, or 0 once a corner of the ego's box leaves the drivable area;
- TTC: 1, or 0 once the ego's box, carried 0, 0.3, 0.6 or 0.9 s on along its plan, overlaps a
  road user's box at that time, for a road user ahead of it (NAVSIM's rule);
- C: 1 if NAVSIM's six comfort checks hold in every 4 s window of the executed trajectory;
- EP: progress along the route relative to the expert's on the same seed, in [0, 1];
- PDMS = NC · DAC · (5·TTC + 5·EP + 2·C) / 12.
"""
from __future__ import annotations

import math

import numpy as np

# NAVSIM's comfort bounds (pdm_comfort_metrics.py; nuPlan's), open intervals.
MAX_ABS_MAG_JERK = 8.37  # m/s^3
MAX_ABS_LAT_ACCEL = 4.89  # m/s^2
MAX_LON_ACCEL, MIN_LON_ACCEL = 2.40, -4.05  # m/s^2
MAX_ABS_YAW_ACCEL = 1.93  # rad/s^2
MAX_ABS_LON_JERK = 4.13  # m/s^3
MAX_ABS_YAW_RATE = 0.95  # rad/s
# NAVSIM scores a 4 s plan of 41 states at 10 Hz; comfort here scores every such window.
COMFORT_WINDOW = 41
COMFORT_MIN_STATES = 5  # the yaw acceleration's order-3 filter needs more than 4 samples
# NAVSIM smooths the acceleration over 8 samples before the jerk's derivative; an odd window
# here (see _odd): 7.
ACC_SMOOTH_WINDOW = 7

# TTC: projections 0, 0.3, 0.6 and 0.9 s ahead (NAVSIM's np.arange(0, 10, 3) steps of 0.1 s).
TTC_HORIZON_STEPS = (0, 3, 6, 9)
TTC_STOPPED_SPEED = 5e-3  # m/s, NAVSIM's stopped_speed_threshold of the TTC check
STOPPED_SPEED = 5e-2  # m/s, nuPlan's stopped threshold of the collision classes
AHEAD_DEG, BEHIND_DEG = 30.0, 150.0  # nuPlan's is_agent_ahead / is_agent_behind tolerances
# A box corner counts as on the drivable area within this distance of a lane (highway-env's
# drivable area is the union of its lane tubes, with slivers missing where lanes join).
DAC_MARGIN_M = 0.5
EP_MIN_PROGRESS_M = 5.0  # NAVSIM: below this reference progress EP is 1
WEIGHTS = {"ttc": 5.0, "ep": 5.0, "c": 2.0}


def wrap(a):
    return np.pi - np.mod(np.pi - np.asarray(a, np.float64), 2.0 * np.pi)


# ---------------------------------------------------------------------------------------------
# Geometry


def box_corners(x, y, yaw, length, width) -> np.ndarray:
    """Corners [..., 4, 2] of boxes centred at (x, y) with heading yaw (front-left first)."""
    x, y, yaw, length, width = (np.asarray(v, np.float64) for v in (x, y, yaw, length, width))
    c, s = np.cos(yaw), np.sin(yaw)
    a = np.stack([length / 2, -length / 2, -length / 2, length / 2], -1)
    b = np.stack([width / 2, width / 2, -width / 2, -width / 2], -1)
    cx = x[..., None] + a * c[..., None] - b * s[..., None]
    cy = y[..., None] + a * s[..., None] + b * c[..., None]
    return np.stack([cx, cy], -1)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of box a (x, y, yaw, length, width) [5] against boxes b [N, 5] → [N] bool."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64).reshape(-1, 5)
    if len(b) == 0:
        return np.zeros(0, bool)
    ca = box_corners(*a)  # [4,2]
    cb = box_corners(b[:, 0], b[:, 1], b[:, 2], b[:, 3], b[:, 4])  # [N,4,2]
    out = np.ones(len(b), bool)
    yaws = [np.full(len(b), a[2]), b[:, 2]]
    for yaw in yaws:
        for ax in (np.stack([np.cos(yaw), np.sin(yaw)], -1), np.stack([-np.sin(yaw), np.cos(yaw)], -1)):
            pa = np.einsum("kj,nj->nk", ca, ax)  # [N,4]
            pb = np.einsum("nkj,nj->nk", cb, ax)
            sep = (pa.max(1) < pb.min(1)) | (pb.max(1) < pa.min(1))
            out &= ~sep
    return out


def points_on_drivable(pts: np.ndarray, tube_a: np.ndarray, tube_b: np.ndarray, tube_hw: np.ndarray,
                       joint: np.ndarray, joint_hw: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Whether each point [P, 2] lies on the drivable area of raster.MapLayers (a lane segment's
    span within its half width, or within the half width of an interior vertex), the half
    widths grown by `margin` → [P] bool."""
    p = np.asarray(pts, np.float64).reshape(-1, 2)
    tube_hw, joint_hw = tube_hw + margin, joint_hw + margin
    out = np.zeros(len(p), bool)
    if len(tube_a):
        v = tube_b - tube_a
        ll = np.maximum((v * v).sum(1), 1e-12)
        d = p[:, None, :] - tube_a[None]
        t = (d * v[None]).sum(-1) / ll
        perp = np.abs(d[..., 0] * v[None, :, 1] - d[..., 1] * v[None, :, 0]) / np.sqrt(ll)
        out |= ((t >= 0) & (t <= 1) & (perp <= tube_hw[None])).any(1)
    if len(joint):
        out |= (np.hypot(p[:, None, 0] - joint[None, :, 0], p[:, None, 1] - joint[None, :, 1]) <= joint_hw[None]).any(1)
    return out


def polyline_arclength(line: np.ndarray) -> np.ndarray:
    seg = np.hypot(*np.diff(line, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(seg)])


def project_on_polyline(line: np.ndarray, pt, near_s: float | None = None, window_m: float = 60.0) -> float:
    """Arc length of the point's projection on the polyline [n, 2]; with `near_s`, only the
    segments within `window_m` of that arc length are considered (a route that passes near
    itself, as around a roundabout, is then followed rather than jumped along)."""
    q = np.asarray(line, np.float64)
    s = polyline_arclength(q)
    a, v = q[:-1], q[1:] - q[:-1]
    ll = np.maximum((v * v).sum(1), 1e-12)
    d = np.asarray(pt, np.float64) - a
    t = np.clip((d * v).sum(1) / ll, 0.0, 1.0)
    dist = np.hypot(*(d - t[:, None] * v).T)
    if near_s is not None:
        far = (s[1:] < near_s - window_m) | (s[:-1] > near_s + window_m)
        dist = np.where(far, np.inf, dist)
    k = int(np.argmin(dist))
    return float(s[k] + t[k] * math.sqrt(ll[k]))


# ---------------------------------------------------------------------------------------------
# Lanes (NAVSIM's "ego in multiple lanes")


class LaneTubes:
    """The lane tubes of raster.MapLayers with the lane each piece belongs to, so that a point
    can be tested against one lane at a time (NAVSIM's lane and lane-connector polygons)."""

    def __init__(self, centres: list, widths: list):
        a, b, hw, la, j, jhw, jl = [], [], [], [], [], [], []
        for i, (line, w) in enumerate(zip(centres, widths)):
            line = np.asarray(line, np.float64)
            if len(line) < 2:
                continue
            a.append(line[:-1]), b.append(line[1:]), hw.append(np.full(len(line) - 1, 0.5 * w))
            la.append(np.full(len(line) - 1, i))
            j.append(line[1:-1]), jhw.append(np.full(len(line) - 2, 0.5 * w)), jl.append(np.full(len(line) - 2, i))
        cat = lambda xs, shape: np.concatenate(xs) if xs else np.zeros(shape)
        self.n = len(centres)
        self.a, self.b, self.hw, self.lane = cat(a, (0, 2)), cat(b, (0, 2)), cat(hw, (0,)), cat(la, (0,)).astype(int)
        self.j, self.jhw, self.jlane = cat(j, (0, 2)), cat(jhw, (0,)), cat(jl, (0,)).astype(int)

    def containment(self, pts: np.ndarray) -> np.ndarray:
        """[P, n_lanes] bool: whether point p lies on lane l (a segment's span within the half
        width, or within the half width of an interior vertex)."""
        p = np.asarray(pts, np.float64).reshape(-1, 2)
        out = np.zeros((len(p), self.n), bool)
        if len(self.a):
            v = self.b - self.a
            ll = np.maximum((v * v).sum(1), 1e-12)
            d = p[:, None, :] - self.a[None]
            t = (d * v[None]).sum(-1) / ll
            perp = np.abs(d[..., 0] * v[None, :, 1] - d[..., 1] * v[None, :, 0]) / np.sqrt(ll)
            hit = (t >= 0) & (t <= 1) & (perp <= self.hw[None])
            for k in range(len(p)):
                out[k, self.lane[hit[k]]] = True
        if len(self.j):
            hit = np.hypot(p[:, None, 0] - self.j[None, :, 0], p[:, None, 1] - self.j[None, :, 1]) <= self.jhw[None]
            for k in range(len(p)):
                out[k, self.jlane[hit[k]]] = True
        return out


def in_multiple_lanes(corner_lanes: np.ndarray) -> bool:
    """NAVSIM: more than one lane holds a corner of the ego's box, and no lane holds all four.
    `corner_lanes` is LaneTubes.containment of the four corners."""
    c = np.asarray(corner_lanes, bool)
    return bool((c.any(0).sum() > 1) and not c.all(0).any())


# ---------------------------------------------------------------------------------------------
# Comfort (NAVSIM v1, pdm_comfort_metrics.py)


def _savgol(y: np.ndarray, window: int, order: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    from scipy.signal import savgol_filter

    return savgol_filter(np.asarray(y, np.float64), window_length=window, polyorder=order, deriv=deriv, delta=delta)


def _odd(w: int) -> int:
    """An odd window (scipy centres an even one half a sample off in the interior but not in its
    edge fits, which puts a step into any ramp)."""
    return w if w % 2 else w - 1


def comfort_signals(dt: float, lon_acc: np.ndarray, lat_acc: np.ndarray, yaw: np.ndarray) -> dict:
    """NAVSIM's six smoothed comfort signals of one trajectory sampled every dt (NAVSIM scores its
    4 s plans, 41 states): longitudinal and lateral acceleration smoothed by a Savitzky–Golay
    filter of order 2 over the whole trajectory; jerk (of the acceleration's magnitude) and
    longitudinal jerk as the order-2 Savitzky–Golay derivative over the whole trajectory of the
    acceleration smoothed over ACC_SMOOTH_WINDOW samples; yaw rate and yaw acceleration as
    Savitzky–Golay derivatives of the unwrapped heading over 5 samples (orders 2 and 3). Values
    rounded to 1e-8 as NAVSIM does. Windows are odd (_odd)."""
    ax, ay = np.asarray(lon_acc, np.float64), np.asarray(lat_acc, np.float64)
    n = _odd(len(ax))
    ax, ay, yaw = ax[-n:], ay[-n:], np.asarray(yaw, np.float64)[-n:]
    yaw_u = np.unwrap(yaw)
    r = lambda v: np.round(v, 8)
    ws = min(ACC_SMOOTH_WINDOW, n)
    w5 = min(5, n)
    return {
        "lon_acc": r(_savgol(ax, n, 2)),
        "lat_acc": r(_savgol(ay, n, 2)),
        "jerk": r(_savgol(r(_savgol(np.hypot(ax, ay), ws, 2)), n, 2, deriv=1, delta=dt)),
        "lon_jerk": r(_savgol(r(_savgol(ax, ws, 2)), n, 2, deriv=1, delta=dt)),
        "yaw_rate": r(_savgol(yaw_u, w5, 2, deriv=1, delta=dt)),
        "yaw_acc": r(_savgol(yaw_u, w5, 3, deriv=2, delta=dt)),
    }


# Each signal's open interval (NAVSIM's _within_bound is strict on both sides).
COMFORT_BOUNDS = {"lon_acc": (MIN_LON_ACCEL, MAX_LON_ACCEL), "lat_acc": (-MAX_ABS_LAT_ACCEL, MAX_ABS_LAT_ACCEL),
                  "jerk": (-MAX_ABS_MAG_JERK, MAX_ABS_MAG_JERK), "lon_jerk": (-MAX_ABS_LON_JERK, MAX_ABS_LON_JERK),
                  "yaw_rate": (-MAX_ABS_YAW_RATE, MAX_ABS_YAW_RATE), "yaw_acc": (-MAX_ABS_YAW_ACCEL, MAX_ABS_YAW_ACCEL)}


def comfort_checks(dt: float, lon_acc, lat_acc, yaw) -> dict:
    """{signal: within its bounds over the whole trajectory} for NAVSIM's six checks."""
    sig = comfort_signals(dt, lon_acc, lat_acc, yaw)
    return {k: bool(((v > COMFORT_BOUNDS[k][0]) & (v < COMFORT_BOUNDS[k][1])).all()) for k, v in sig.items()}


def executed_accelerations(dt: float, speed: np.ndarray, yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Longitudinal acceleration (the forward difference of the speed: what highway-env's Euler
    step applied) and lateral acceleration v·ψ̇ (ψ̇ the forward difference of the unwrapped
    heading) of executed states; the last sample repeats the one before."""
    v = np.asarray(speed, np.float64)
    yaw_u = np.unwrap(np.asarray(yaw, np.float64))
    if len(v) < 2:
        return np.zeros(len(v)), np.zeros(len(v))
    ax = np.append(np.diff(v) / dt, (v[-1] - v[-2]) / dt)
    yr = np.append(np.diff(yaw_u) / dt, (yaw_u[-1] - yaw_u[-2]) / dt)
    return ax, v * yr


def comfort_windows(n: int, tick_every: int, window: int = COMFORT_WINDOW) -> list[tuple[int, int]]:
    """The [start, end) windows of an n-state episode that comfort scores: one of `window`
    states from every replanning tick that has a whole window ahead, and the last `window`
    states (all of them when the episode is shorter)."""
    if n <= window:
        return [(0, n)]
    out = [(k, k + window) for k in range(0, n - window + 1, tick_every)]
    if out[-1][1] != n:
        out.append((n - window, n))
    return out


def comfort(dt: float, speed: np.ndarray, yaw: np.ndarray, tick_every: int = 5) -> tuple[float, dict]:
    """C ∈ {0, 1} of an executed trajectory: NAVSIM's six checks hold in every 4 s window
    (comfort_windows), and per check the number of windows that failed it. An episode of fewer
    than COMFORT_MIN_STATES states is not judged (C = 1)."""
    v, yaw = np.asarray(speed, np.float64), np.asarray(yaw, np.float64)
    fails = {k: 0 for k in COMFORT_BOUNDS}
    if len(v) < COMFORT_MIN_STATES:
        return 1.0, {"windows": 0, "failed": fails}
    ax, ay = executed_accelerations(dt, v, yaw)
    wins = comfort_windows(len(v), tick_every)
    for lo, hi in wins:
        for k, ok in comfort_checks(dt, ax[lo:hi], ay[lo:hi], yaw[lo:hi]).items():
            fails[k] += int(not ok)
    return float(not any(fails.values())), {"windows": len(wins), "failed": fails}


# ---------------------------------------------------------------------------------------------
# Polygons, headings


def convex_overlap(p: np.ndarray, q: np.ndarray) -> bool:
    """Separating-axis test of two convex polygons (or a polygon and a segment) given by their
    vertices in order [k, 2]; touching counts as overlapping (shapely's `intersects`)."""
    p, q = np.asarray(p, np.float64), np.asarray(q, np.float64)
    for poly in (p, q):
        m = len(poly)
        for i in range(m if m > 2 else 1):
            e = poly[(i + 1) % m] - poly[i]
            ax = np.array([-e[1], e[0]])
            if not ax.any():
                continue
            a, b = p @ ax, q @ ax
            if a.max() < b.min() or b.max() < a.min():
                return False
    return True


def relative_angle(ego_pose, point) -> float:
    """Angle between the ego's heading and the direction from the ego to the point (rad, in
    [0, π]); 0 where they coincide."""
    d = np.asarray(point[:2], np.float64) - np.asarray(ego_pose[:2], np.float64)
    n = math.hypot(d[0], d[1])
    if n < 1e-9:
        return 0.0
    c = (d[0] * math.cos(ego_pose[2]) + d[1] * math.sin(ego_pose[2])) / n
    return math.acos(max(-1.0, min(1.0, c)))


def is_agent_ahead(ego_pose, point) -> bool:
    return relative_angle(ego_pose, point) < math.radians(AHEAD_DEG)


def is_agent_behind(ego_pose, point) -> bool:
    return relative_angle(ego_pose, point) > math.radians(BEHIND_DEG)


# ---------------------------------------------------------------------------------------------
# Time to collision (NAVSIM v1, PDMScorer._calculate_ttc)


def pose_along_plan(actual, plan_t: np.ndarray, plan_pose: np.ndarray, tau: float, h: float) -> np.ndarray:
    """The ego's pose h seconds on along its plan: the plan's motion from its time tau to tau + h
    (poses [T, 3] at times plan_t, world frame, interpolated), applied from the actual pose."""
    tt = np.asarray(plan_t, np.float64)
    pp = np.asarray(plan_pose, np.float64)
    yaw_u = np.unwrap(pp[:, 2])

    def at(s):
        s = float(np.clip(s, tt[0], tt[-1]))
        return np.array([np.interp(s, tt, pp[:, 0]), np.interp(s, tt, pp[:, 1]), np.interp(s, tt, yaw_u)])

    a, b = at(tau), at(tau + h)
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    lx, ly = c * dx + s * dy, -s * dx + c * dy  # the plan's displacement in its frame at tau
    x, y, yaw = float(actual[0]), float(actual[1]), float(actual[2])
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([x + c * lx - s * ly, y + s * lx + c * ly, yaw + (b[2] - a[2])])


# Plan consistency: how far each new plan moves the ego's position h seconds ahead from where the
# plan before it had put it (not part of PDMS; a planner whose plans flip between replans weaves
# when they are tracked faithfully).
PLAN_CHANGE_HORIZONS_S = (1.0, 2.0)


def _plan_xy_at(times: np.ndarray, poses: np.ndarray, tau: float) -> np.ndarray:
    return np.array([np.interp(tau, times, poses[:, 0]), np.interp(tau, times, poses[:, 1])])


def plan_change(plans: list, horizons=PLAN_CHANGE_HORIZONS_S) -> dict | None:
    """Mean over consecutive plan pairs of the distance between the new plan's position h s after
    it was made and the previous plan's position at the same time, for each h: {"<h>s": total,
    "<h>s_lateral": its component across the previous plan's direction there}, in metres.

    plans: (t0, times [T + 1] from 0, world poses [T + 1, 3]) per replan, in time order (the
    first pose is where the ego was). Pairs whose previous plan does not reach that time are
    skipped; None when no pair counts (fewer than two plans)."""
    sums = {h: [0.0, 0.0, 0] for h in horizons}
    for (ta, times_a, pa), (tb, times_b, pb) in zip(plans, plans[1:]):
        times_a, pa = np.asarray(times_a, np.float64), np.asarray(pa, np.float64)
        times_b, pb = np.asarray(times_b, np.float64), np.asarray(pb, np.float64)
        for h in horizons:
            tau_a = tb + h - ta
            if tau_a > times_a[-1] + 1e-9 or h > times_b[-1] + 1e-9:
                continue
            qa, qb = _plan_xy_at(times_a, pa, tau_a), _plan_xy_at(times_b, pb, h)
            # The previous plan's direction at tau_a, from its neighbouring points.
            eps = 0.05
            d = _plan_xy_at(times_a, pa, min(tau_a + eps, times_a[-1])) - _plan_xy_at(times_a, pa, max(tau_a - eps, 0.0))
            n = float(np.hypot(*d))
            yaw = math.atan2(d[1], d[0]) if n > 1e-6 else float(np.interp(tau_a, times_a, np.unwrap(pa[:, 2])))
            dx, dy = qb - qa
            sums[h][0] += math.hypot(float(dx), float(dy))
            sums[h][1] += abs(-math.sin(yaw) * float(dx) + math.cos(yaw) * float(dy))
            sums[h][2] += 1
    if not any(v[2] for v in sums.values()):
        return None
    out = {}
    for h, (tot, lat, n) in sums.items():
        key = f"{h:g}s"
        out[key] = round(tot / n, 4) if n else None
        out[f"{key}_lateral"] = round(lat / n, 4) if n else None
    return out


def ttc_score(ego: np.ndarray, ego_speed: np.ndarray, ego_future: np.ndarray, others: list,
              multi_or_off: np.ndarray, size: tuple[float, float], horizon_steps=TTC_HORIZON_STEPS) -> tuple[float, int | None]:
    """TTC ∈ {0, 1} and the first step of a violation.

    ego [K, 3] the executed poses; ego_speed [K]; ego_future [K, len(horizon_steps), 3] the ego's
    pose each horizon on along its plan (pose_along_plan); others: per step an [N, 6] array (id,
    x, y, yaw, length, width) of the road users' actual boxes; multi_or_off [K] whether the ego is
    in multiple lanes or off the drivable area. As NAVSIM: at step k, with the ego moving (speed
    ≥ 5e-3 m/s), its box at horizon h overlapping a road user's box at step k + h is a violation
    when the road user is ahead of the ego (within 30° of its heading) or, with the ego in
    multiple lanes or off the drivable area, not behind it (beyond 150°); a road user whose overlap
    is not a violation is ignored from then on. Past the last step, the road users keep their
    last boxes."""
    K = len(ego)
    ignored: set = set()
    for k in range(K):
        if ego_speed[k] < TTC_STOPPED_SPEED:
            continue
        for hi, h in enumerate(horizon_steps):
            o = others[min(k + h, K - 1)]
            if len(o) == 0:
                continue
            e = ego_future[k, hi]
            eb = box_corners(e[0], e[1], e[2], size[0], size[1])
            near = np.hypot(o[:, 1] - e[0], o[:, 2] - e[1]) < 0.5 * (size[0] + np.hypot(o[:, 4], o[:, 5])) + 1.0
            for row in o[near]:
                tid = int(row[0])
                if tid in ignored:
                    continue
                if not convex_overlap(eb, box_corners(row[1], row[2], row[3], row[4], row[5])):
                    continue
                if is_agent_ahead(ego[k], row[1:3]) or (multi_or_off[k] and not is_agent_behind(ego[k], row[1:3])):
                    return 0.0, k
                ignored.add(tid)
    return 1.0, None


# ---------------------------------------------------------------------------------------------
# Collisions (NAVSIM v1, get_collision_type and PDMScorer._calculate_no_at_fault_collision)


def collision_type(ego: np.ndarray, ego_speed: float, other: np.ndarray, other_speed: float) -> str:
    """ego (x, y, yaw, length, width), other the same: stopped_ego (ego ≤ 0.05 m/s),
    stopped_track (the other ≤ 0.05 m/s), active_rear (the other's centre more than 150° off the
    ego's heading), active_front (the ego's front edge touches the other's box), else
    active_lateral."""
    if ego_speed <= STOPPED_SPEED:
        return "stopped_ego"
    if other_speed <= STOPPED_SPEED:
        return "stopped_track"
    if is_agent_behind(ego[:3], other[:2]):
        return "active_rear"
    corners = box_corners(*ego[:5])
    front_edge = corners[[0, 3]]
    if convex_overlap(front_edge, box_corners(*np.asarray(other[:5], np.float64))):
        return "active_front"
    return "active_lateral"


def at_fault(kind: str, multi_or_off: bool) -> bool:
    """NAVSIM: at fault when the ego hits a stopped road user, hits one with its front edge, or
    collides sideways while in multiple lanes or off the drivable area."""
    if kind in ("stopped_track", "active_front"):
        return True
    return kind == "active_lateral" and bool(multi_or_off)


# ---------------------------------------------------------------------------------------------
# Scores


def ego_progress(progress_m: float, reference_m: float | None) -> float:
    if reference_m is None or not math.isfinite(reference_m):
        return float("nan")
    if reference_m < EP_MIN_PROGRESS_M:
        return 1.0
    return float(min(max(progress_m / reference_m, 0.0), 1.0))


def pdms(nc: float, dac: float, ttc: float, ep: float, c: float) -> float:
    w = WEIGHTS
    return float(nc * dac * (w["ttc"] * ttc + w["ep"] * ep + w["c"] * c) / (w["ttc"] + w["ep"] + w["c"]))


def drivable_compliance(corners_ok: np.ndarray) -> float:
    """DAC from per-step flags 'every corner on the drivable area'."""
    return float(np.asarray(corners_ok, bool).all())


def aggregate(episodes: list[dict]) -> dict:
    """Means over episodes of the scores and the rates."""
    keys = ("pdms", "nc", "dac", "ttc", "ep", "c", "collision", "at_fault_collision", "completed", "mean_speed",
            "progress_m")
    out: dict = {"episodes": len(episodes)}
    for k in keys:
        vals = [float(e[k]) for e in episodes if k in e and e[k] is not None and math.isfinite(float(e[k]))]
        out[k] = float(np.mean(vals)) if vals else float("nan")
    return out
