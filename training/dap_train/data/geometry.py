"""Frame changes and the crop of lane geometry to a disc around the ego."""
from __future__ import annotations

import numpy as np

from dap_train.data.world import wrap


def to_frame(points: np.ndarray, pose) -> np.ndarray:
    """World points [..., 2] → the frame of `pose` = world (x, y, yaw): x forward, y left."""
    x0, y0, yaw0 = (float(v) for v in pose)
    c, s = np.cos(yaw0), np.sin(yaw0)
    p = np.asarray(points, np.float64)
    dx, dy = p[..., 0] - x0, p[..., 1] - y0
    return np.stack([c * dx + s * dy, -s * dx + c * dy], -1)


def poses_to_frame(poses: np.ndarray, pose) -> np.ndarray:
    """World poses [..., 3] (x, y, yaw) → the frame of `pose`, yaw wrapped to (−π, π]."""
    p = np.asarray(poses, np.float64)
    xy = to_frame(p[..., :2], pose)
    return np.concatenate([xy, wrap(p[..., 2:3] - float(pose[2]))], -1)


def clip_to_disc(centre: np.ndarray, sides: list[np.ndarray], c: np.ndarray, radius: float
                 ) -> list[tuple[np.ndarray, list[np.ndarray]]]:
    """The parts of a polyline inside the disc (c, radius), each with its end points on the
    circle; `sides` are polylines at the same stations, cut at the same parameters (so a lane's
    side lines stay paired with its centre line). Returns [(centre [m,2], [side [m,2], …])]."""
    p = np.asarray(centre, np.float64)
    if len(p) < 2:
        return []
    a, v = p[:-1] - c, p[1:] - p[:-1]
    aa = (v * v).sum(1)
    b = (a * v).sum(1)
    cc = (a * a).sum(1) - radius * radius
    disc = b * b - aa * cc
    ok = (disc >= 0.0) & (aa > 1e-12)
    sq = np.sqrt(np.where(ok, disc, 0.0))
    safe = np.where(aa > 1e-12, aa, 1.0)
    lo = np.where(ok, np.maximum((-b - sq) / safe, 0.0), 1.0)
    hi = np.where(ok, np.minimum((-b + sq) / safe, 1.0), 0.0)
    inside = ok & (lo <= hi)
    out = []
    i, n = 0, len(inside)
    while i < n:
        if not inside[i]:
            i += 1
            continue
        j = i
        # A run continues while each segment leaves through its far end into the next.
        while j + 1 < n and inside[j + 1] and hi[j] >= 1.0 and lo[j + 1] <= 0.0:
            j += 1

        def cut(line: np.ndarray) -> np.ndarray:
            q = np.asarray(line, np.float64)
            start = q[i] + lo[i] * (q[i + 1] - q[i])
            end = q[j] + hi[j] * (q[j + 1] - q[j])
            return np.concatenate([start[None], q[i + 1:j + 1], end[None]])

        piece = cut(p)
        if np.hypot(*(piece[-1] - piece[0])) > 1e-6 or len(piece) > 2:
            out.append((piece, [cut(s) for s in sides]))
        i = j + 1
    return out


def point_on_lanes(pt: np.ndarray, centres: list[np.ndarray], widths: list[float]) -> bool:
    """Whether a point lies on any lane (inside a segment's span within the half width, or
    within the half width of an interior vertex): the drivable area of raster.MapLayers."""
    for line, w in zip(centres, widths):
        q = np.asarray(line, np.float64)
        a, v = q[:-1], q[1:] - q[:-1]
        ll = np.maximum((v * v).sum(1), 1e-12)
        d = pt - a
        t = (d * v).sum(1) / ll
        perp = np.abs(d[:, 0] * v[:, 1] - d[:, 1] * v[:, 0]) / np.sqrt(ll)
        if ((t >= 0) & (t <= 1) & (perp <= w / 2)).any():
            return True
        if len(q) > 2 and (np.hypot(*(q[1:-1] - pt).T) <= w / 2).any():
            return True
    return False
