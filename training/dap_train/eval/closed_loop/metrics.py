"""PDMS-style closed-loop metrics (NAVSIM's PDM score adapted to highway-env episodes).

Every function here is pure (numpy arrays in, numbers out) so that the definitions can be
tested on hand-built trajectories; `docs/CLOSED_LOOP.md` states them and where they differ
from NAVSIM.

Per episode, from the executed 10 Hz ego states:
- NC: 1, or 0 after an at-fault collision with a vehicle (0.5 with a static obstacle);
- DAC: 1, or 0 once a corner of the ego's box leaves the drivable area;
- TTC: 1, or 0 once the ego, moving, would overlap a road user ahead of it under a
  constant-velocity projection of both at 0, 0.3, 0.6 or 0.9 s;
- C: 1 if nuPlan's comfort bounds hold over the whole executed trajectory;
- EP: progress along the route relative to the expert's on the same seed, in [0, 1];
- PDMS = NC · DAC · (5·TTC + 5·EP + 2·C) / 12.
"""
from __future__ import annotations

import math

import numpy as np

# nuPlan's comfort bounds (as NAVSIM uses them).
MAX_ABS_MAG_JERK = 8.37  # m/s^3
MAX_ABS_LAT_ACCEL = 4.89  # m/s^2
MAX_LON_ACCEL, MIN_LON_ACCEL = 2.40, -4.05  # m/s^2
MAX_ABS_YAW_ACCEL = 1.93  # rad/s^2
MAX_ABS_LON_JERK = 4.13  # m/s^3
MAX_ABS_YAW_RATE = 0.95  # rad/s
# Savitzky–Golay derivative filter of the comfort metrics (nuPlan: polynomial order 2).
SG_WINDOW, SG_ORDER = 7, 2

TTC_HORIZONS_S = (0.0, 0.3, 0.6, 0.9)
# A box corner counts as on the drivable area within this distance of a lane (highway-env's
# drivable area is the union of its lane tubes, with slivers missing where lanes join).
DAC_MARGIN_M = 0.5
STOPPED_SPEED = 5e-2  # m/s, nuPlan's stopped-speed threshold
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
# Comfort


def savgol_derivative(y: np.ndarray, dt: float, deriv: int, window: int = SG_WINDOW, order: int = SG_ORDER) -> np.ndarray:
    """Savitzky–Golay derivative of a uniformly sampled signal: a least-squares polynomial of
    `order` over `window` samples around each sample (the first/last window at the ends)."""
    y = np.asarray(y, np.float64)
    n = len(y)
    if n < 2:
        return np.zeros(n)
    w = min(window if window % 2 else window - 1, n if n % 2 else n - 1)
    order = min(order, w - 1)
    if w < 2 or order < deriv:
        return np.zeros(n)
    half = w // 2
    out = np.empty(n)
    ts = (np.arange(w) - half) * dt
    vander = np.vander(ts, order + 1, increasing=True)
    pinv = np.linalg.pinv(vander)  # [order+1, w]
    for i in range(n):
        lo = min(max(i - half, 0), n - w)
        coef = pinv @ y[lo:lo + w]
        tau = (i - (lo + half)) * dt
        # d^deriv/dt^deriv of sum c_k t^k at tau
        val = 0.0
        for k in range(deriv, order + 1):
            val += coef[k] * math.factorial(k) / math.factorial(k - deriv) * tau ** (k - deriv)
        out[i] = val
    return out


def comfort(dt: float, x: np.ndarray, y: np.ndarray, yaw: np.ndarray, speed: np.ndarray) -> tuple[float, dict]:
    """C ∈ {0, 1} over a trajectory sampled every dt, and the extreme values (nuPlan's six
    checks: longitudinal acceleration range, |lateral acceleration|, |jerk|, |longitudinal
    jerk|, |yaw rate|, |yaw acceleration|)."""
    yaw_u = np.unwrap(np.asarray(yaw, np.float64))
    v = np.asarray(speed, np.float64)
    if len(v) < 3:
        return 1.0, {}
    lon_acc = savgol_derivative(v, dt, 1)
    yaw_rate = savgol_derivative(yaw_u, dt, 1)
    yaw_acc = savgol_derivative(yaw_u, dt, 2)
    lat_acc = v * yaw_rate
    lon_jerk = savgol_derivative(lon_acc, dt, 1)
    lat_jerk = savgol_derivative(lat_acc, dt, 1)
    jerk = np.hypot(lon_jerk, lat_jerk)
    ext = {"lon_acc_max": float(lon_acc.max()), "lon_acc_min": float(lon_acc.min()),
           "lat_acc_abs": float(np.abs(lat_acc).max()), "jerk_abs": float(jerk.max()),
           "lon_jerk_abs": float(np.abs(lon_jerk).max()), "yaw_rate_abs": float(np.abs(yaw_rate).max()),
           "yaw_acc_abs": float(np.abs(yaw_acc).max())}
    ok = (MIN_LON_ACCEL <= ext["lon_acc_min"] and ext["lon_acc_max"] <= MAX_LON_ACCEL
          and ext["lat_acc_abs"] <= MAX_ABS_LAT_ACCEL and ext["jerk_abs"] <= MAX_ABS_MAG_JERK
          and ext["lon_jerk_abs"] <= MAX_ABS_LON_JERK and ext["yaw_rate_abs"] <= MAX_ABS_YAW_RATE
          and ext["yaw_acc_abs"] <= MAX_ABS_YAW_ACCEL)
    return float(ok), ext


# ---------------------------------------------------------------------------------------------
# Time to collision and collisions


def ttc_violation(ego: np.ndarray, ego_speed: float, others: np.ndarray, horizons=TTC_HORIZONS_S) -> bool:
    """ego: (x, y, yaw, length, width); others: [N, 6] (x, y, yaw, length, width, speed). Both
    move on at constant velocity along their headings; a violation is an overlap at one of
    the horizons with a road user whose centre is ahead of the ego's centre, while the ego
    moves (NAVSIM ignores collisions from behind and when the ego is stopped)."""
    if ego_speed <= STOPPED_SPEED or len(others) == 0:
        return False
    o = np.asarray(others, np.float64).reshape(-1, 6)
    ex, ey, eyaw = float(ego[0]), float(ego[1]), float(ego[2])
    hx, hy = math.cos(eyaw), math.sin(eyaw)
    ahead = (o[:, 0] - ex) * hx + (o[:, 1] - ey) * hy > 0.0
    near = np.hypot(o[:, 0] - ex, o[:, 1] - ey) < 10.0 + (ego_speed + o[:, 5]) * max(horizons) + float(ego[3])
    o = o[ahead & near]
    if len(o) == 0:
        return False
    for h in horizons:
        e = np.array([ex + hx * ego_speed * h, ey + hy * ego_speed * h, eyaw, ego[3], ego[4]])
        b = o[:, :5].copy()
        b[:, 0] += np.cos(o[:, 2]) * o[:, 5] * h
        b[:, 1] += np.sin(o[:, 2]) * o[:, 5] * h
        if boxes_overlap(e, b).any():
            return True
    return False


def collision_type(ego: np.ndarray, ego_speed: float, other: np.ndarray, other_speed: float) -> str:
    """nuPlan's collision classes: stopped_ego, stopped_track, active_rear (the other is behind
    the ego), active_front (the ego's front edge touches the other), else active_lateral."""
    if ego_speed <= STOPPED_SPEED:
        return "stopped_ego"
    if other_speed <= STOPPED_SPEED:
        return "stopped_track"
    ex, ey, eyaw = float(ego[0]), float(ego[1]), float(ego[2])
    hx, hy = math.cos(eyaw), math.sin(eyaw)
    if (other[0] - ex) * hx + (other[1] - ey) * hy < 0.0:
        return "active_rear"
    # The front edge as a thin box: the front 10% of the ego.
    fl = 0.1 * float(ego[4])
    front = np.array([ex + hx * (ego[3] / 2 - fl / 2), ey + hy * (ego[3] / 2 - fl / 2), eyaw, fl, ego[4]])
    if boxes_overlap(front, np.asarray(other[:5])[None]).any():
        return "active_front"
    return "active_lateral"


def at_fault(kind: str, ego_in_one_lane: bool) -> bool:
    """nuPlan: the ego is at fault when it hits a stopped road user, hits one with its front, or
    collides sideways while not in a single lane (changing lanes, cutting a corner)."""
    if kind in ("stopped_track", "active_front"):
        return True
    if kind == "active_lateral":
        return not ego_in_one_lane
    return False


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
