"""Renders the semantic BEV raster (manifest raster spec) in the ego frame from world geometry:
lane centre lines, lane dividers, a drivable corridor and oriented vehicle boxes."""
from __future__ import annotations

import numpy as np

from dap_train.config import RasterSpec


def pixel_grid(spec: RasterSpec) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame (x, y) of every pixel centre, each [H, W]."""
    r = np.arange(spec.height)[:, None]
    c = np.arange(spec.width)[None, :]
    x = (spec.ego_row - r) * spec.meters_per_pixel
    y = (spec.ego_col - c) * spec.meters_per_pixel
    return np.broadcast_to(x, (spec.height, spec.width)).astype(np.float64), \
        np.broadcast_to(y, (spec.height, spec.width)).astype(np.float64)


def to_ego(px: np.ndarray, py: np.ndarray, ego: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """World points → ego frame of `ego` = (x, y, yaw)."""
    ex, ey, eyaw = ego
    c, s = np.cos(eyaw), np.sin(eyaw)
    dx, dy = px - ex, py - ey
    return c * dx + s * dy, -s * dx + c * dy


def _dist_to_polyline(x: np.ndarray, y: np.ndarray, line: np.ndarray) -> np.ndarray:
    d = np.full(x.shape, np.inf)
    for (x0, y0), (x1, y1) in zip(line[:-1], line[1:]):
        vx, vy = x1 - x0, y1 - y0
        ll = vx * vx + vy * vy
        t = np.clip(((x - x0) * vx + (y - y0) * vy) / max(ll, 1e-12), 0.0, 1.0)
        d = np.minimum(d, np.hypot(x - (x0 + t * vx), y - (y0 + t * vy)))
    return d


def _in_box(x, y, box) -> np.ndarray:
    bx, by, byaw, length, width = box
    c, s = np.cos(byaw), np.sin(byaw)
    dx, dy = x - bx, y - by
    u, v = c * dx + s * dy, -s * dx + c * dy
    return (np.abs(u) <= length / 2) & (np.abs(v) <= width / 2)


def render(spec: RasterSpec, ego: tuple[float, float, float], centrelines: list[np.ndarray],
           lane_width: float, dividers: list[np.ndarray], boxes: list[tuple], ego_box: tuple[float, float]) -> np.ndarray:
    """uint8 [C, H, W]; polylines are world [N, 2] arrays, boxes world (x, y, yaw, length, width)."""
    gx, gy = pixel_grid(spec)
    # Pixel centres back into the world frame.
    ex, ey, eyaw = ego
    c, s = np.cos(eyaw), np.sin(eyaw)
    wx, wy = ex + c * gx - s * gy, ey + s * gx + c * gy
    half_px = 0.5 * spec.meters_per_pixel
    out = np.zeros((spec.num_channels, spec.height, spec.width), np.uint8)
    ch = {n: i for i, n in enumerate(spec.channels)}
    drivable = np.zeros(gx.shape, bool)
    centre = np.zeros(gx.shape, bool)
    for line in centrelines:
        d = _dist_to_polyline(wx, wy, line)
        drivable |= d <= lane_width / 2
        centre |= d <= half_px
    divider = np.zeros(gx.shape, bool)
    for line in dividers:
        divider |= _dist_to_polyline(wx, wy, line) <= half_px
    veh = np.zeros(gx.shape, bool)
    for b in boxes:
        veh |= _in_box(wx, wy, b)
    ego_m = _in_box(gx, gy, (0.0, 0.0, 0.0, ego_box[0], ego_box[1]))
    for name, m in (("drivable", drivable), ("lane_centerline", centre), ("lane_divider", divider),
                    ("vehicles", veh), ("ego", ego_m)):
        if name in ch:
            out[ch[name]][m] = 255
    return out


# ---------------------------------------------------------------------------------------------
# Map layers: the same channels from a whole road network (lane tubes, centre lines, painted
# side lines), vectorised over segments so that a frame costs a few milliseconds.


class MapLayers:
    """World-frame segments of one road network, built once and rendered from many poses.

    - tube segments: lane centre lines with the lane's half width; a pixel is drivable when it
      projects inside a segment within the half width, or lies within the half width of an
      interior vertex (which fills the wedges at bends; the lane ends stay square);
    - the same segments draw the centre-line channel;
    - line segments: painted side lines (lane dividers and road edges).
    """

    def __init__(self, centres: list[np.ndarray], widths: list[float], lines: list[np.ndarray]):
        a, b, hw, ja, jhw = [], [], [], [], []
        for line, w in zip(centres, widths):
            line = np.asarray(line, np.float64)
            if len(line) < 2:
                continue
            a.append(line[:-1])
            b.append(line[1:])
            hw.append(np.full(len(line) - 1, 0.5 * w))
            ja.append(line[1:-1])
            jhw.append(np.full(len(line) - 2, 0.5 * w))
        la, lb = [], []
        for line in lines:
            line = np.asarray(line, np.float64)
            if len(line) >= 2:
                la.append(line[:-1])
                lb.append(line[1:])
        cat = lambda xs, shape: np.concatenate(xs) if xs else np.zeros(shape)
        self.tube_a, self.tube_b, self.tube_hw = cat(a, (0, 2)), cat(b, (0, 2)), cat(hw, (0,))
        self.joint, self.joint_hw = cat(ja, (0, 2)), cat(jhw, (0,))
        self.line_a, self.line_b = cat(la, (0, 2)), cat(lb, (0, 2))


def _to_pixels(spec: RasterSpec, ego: tuple[float, float, float], pts: np.ndarray) -> np.ndarray:
    """World points [N,2] → continuous (row, col) [N,2]: the pixel (r, c) has its centre at
    (r, c), and distances scale by 1 / meters_per_pixel (the map is a similarity)."""
    ex, ey, eyaw = ego
    c, s = np.cos(eyaw), np.sin(eyaw)
    dx, dy = pts[:, 0] - ex, pts[:, 1] - ey
    x, y = c * dx + s * dy, -s * dx + c * dy
    m = spec.meters_per_pixel
    return np.stack([spec.ego_row - x / m, spec.ego_col - y / m], 1)


def _clip_rect(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    """Liang–Barsky, vectorised: parameters [t0, t1] of each segment a→b inside the box."""
    d = b - a
    t0, t1 = np.zeros(len(a)), np.ones(len(a))
    for k in range(2):
        for p, q in ((-d[:, k], a[:, k] - lo[k]), (d[:, k], hi[k] - a[:, k])):
            par = np.abs(p) < 1e-12
            with np.errstate(divide="ignore", invalid="ignore"):
                r = q / p
            t0 = np.where(~par & (p < 0), np.maximum(t0, r), t0)
            t1 = np.where(~par & (p > 0), np.minimum(t1, r), t1)
            t1 = np.where(par & (q < 0), -1.0, t1)  # parallel and outside
    return t0, t1


def _stamp_segments(shape: tuple[int, int], a: np.ndarray, b: np.ndarray, thr: np.ndarray, tube: bool) -> np.ndarray:
    """Pixels within thr (pixel units) of the segments a→b [S,2] (row, col): with `tube`, those
    whose foot point lies inside the segment's span (square ends), else the distance to the
    segment. Each segment is cut into pieces of at most one pixel and only the pixels around
    each piece are tested, which holds every pixel that can pass; the test itself is against
    the whole segment."""
    h, w = shape
    out = np.zeros(h * w, bool)
    if len(a) == 0:
        return out
    m = float(thr.max()) + 1.0
    t0, t1 = _clip_rect(a, b, np.array([-m, -m]), np.array([h - 1 + m, w - 1 + m]))
    keep = t1 >= t0
    if not keep.any():
        return out
    a, b, thr, t0, t1 = a[keep], b[keep], thr[keep], t0[keep], t1[keep]
    d = b - a
    # Zero-length segments have no span (and no direction for the perpendicular test).
    real = (d * d).sum(1) > 1e-12
    a, b, thr, t0, t1, d = a[real], b[real], thr[real], t0[real], t1[real], d[real]
    span = (t1 - t0) * np.hypot(d[:, 0], d[:, 1])
    n = np.maximum(np.ceil(span), 1).astype(np.int64)
    seg = np.repeat(np.arange(len(a)), n)
    k = np.arange(len(seg)) - np.repeat(np.cumsum(n) - n, n)
    tm = t0[seg] + (t1 - t0)[seg] * (k + 0.5) / n[seg]
    mid = a[seg] + tm[:, None] * d[seg]
    rad = int(np.ceil(m))
    off = np.arange(-rad, rad + 1)
    dr, dc = np.meshgrid(off, off, indexing="ij")
    pr = (np.rint(mid[:, 0])[:, None] + dr.ravel()).astype(np.int64)
    pc = (np.rint(mid[:, 1])[:, None] + dc.ravel()).astype(np.int64)
    inb = (pr >= 0) & (pr < h) & (pc >= 0) & (pc < w)
    sa, sd = a[seg][:, None, :], d[seg][:, None, :]
    wx, wy = pr - sa[..., 0], pc - sa[..., 1]
    ll = np.maximum(sd[..., 0] ** 2 + sd[..., 1] ** 2, 1e-12)
    t = (wx * sd[..., 0] + wy * sd[..., 1]) / ll
    if tube:
        perp = np.abs(wx * sd[..., 1] - wy * sd[..., 0]) / np.sqrt(ll)
        hit = (t >= 0.0) & (t <= 1.0) & (perp <= thr[seg][:, None])
    else:
        tc = np.clip(t, 0.0, 1.0)
        hit = np.hypot(wx - tc * sd[..., 0], wy - tc * sd[..., 1]) <= thr[seg][:, None]
    hit &= inb
    out[pr[hit] * w + pc[hit]] = True
    return out


def _stamp_discs(shape: tuple[int, int], p: np.ndarray, thr: np.ndarray) -> np.ndarray:
    h, w = shape
    out = np.zeros(h * w, bool)
    if len(p) == 0:
        return out
    rad = int(np.ceil(float(thr.max()))) + 1
    off = np.arange(-rad, rad + 1)
    dr, dc = np.meshgrid(off, off, indexing="ij")
    pr = (np.rint(p[:, 0])[:, None] + dr.ravel()).astype(np.int64)
    pc = (np.rint(p[:, 1])[:, None] + dc.ravel()).astype(np.int64)
    hit = (np.hypot(pr - p[:, :1], pc - p[:, 1:]) <= thr[:, None]) & (pr >= 0) & (pr < h) & (pc >= 0) & (pc < w)
    out[pr[hit] * w + pc[hit]] = True
    return out


def boxes_mask(px: np.ndarray, py: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Pixels (flat world x, y) inside any box (x, y, yaw, length, width) [N,5] → bool [P]."""
    if len(boxes) == 0:
        return np.zeros(px.shape, bool)
    b = np.asarray(boxes, np.float64)
    c, s = np.cos(b[:, 2]), np.sin(b[:, 2])
    dx, dy = px[:, None] - b[:, 0], py[:, None] - b[:, 1]
    u, v = c * dx + s * dy, -s * dx + c * dy
    return ((np.abs(u) <= b[:, 3] / 2) & (np.abs(v) <= b[:, 4] / 2)).any(1)


def render_layers(spec: RasterSpec, ego: tuple[float, float, float], layers: MapLayers,
                  boxes: np.ndarray, ego_box: tuple[float, float]) -> np.ndarray:
    """uint8 [C, H, W] in the ego frame of `ego` = world (x, y, yaw); boxes are world
    (x, y, yaw, length, width) [N,5] of the other road users; the ego's own box is at the origin.
    The same pixel tests as `render` (pixel centres; lines within half a pixel)."""
    shape = (spec.height, spec.width)
    mpp = spec.meters_per_pixel
    px = lambda q: _to_pixels(spec, ego, q)
    ta, tb = px(layers.tube_a), px(layers.tube_b)
    drivable = _stamp_segments(shape, ta, tb, layers.tube_hw / mpp, tube=True)
    drivable |= _stamp_discs(shape, px(layers.joint), layers.joint_hw / mpp)
    half = np.full(len(ta), 0.5)
    centre_m = _stamp_segments(shape, ta, tb, half, tube=False)
    la, lb = px(layers.line_a), px(layers.line_b)
    divider = _stamp_segments(shape, la, lb, np.full(len(la), 0.5), tube=False)
    gx, gy = pixel_grid(spec)
    ex, ey, eyaw = ego
    c, s = np.cos(eyaw), np.sin(eyaw)
    wx, wy = (ex + c * gx - s * gy).ravel(), (ey + s * gx + c * gy).ravel()
    veh = boxes_mask(wx, wy, np.asarray(boxes, np.float64).reshape(-1, 5))
    ego_m = _in_box(gx, gy, (0.0, 0.0, 0.0, ego_box[0], ego_box[1])).ravel()
    n = spec.height * spec.width
    out = np.zeros((spec.num_channels, n), np.uint8)
    for i, name in enumerate(spec.channels):
        m = {"drivable": drivable, "lane_centerline": centre_m, "lane_divider": divider,
             "vehicles": veh, "ego": ego_m}.get(name)
        if m is not None:
            out[i][m] = 255
    return out.reshape(spec.num_channels, spec.height, spec.width)
