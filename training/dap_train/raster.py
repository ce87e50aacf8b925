"""Renders the semantic BEV raster (manifest raster spec) in the ego frame from world geometry:
lane centre lines, lane dividers, a drivable corridor and oriented vehicle boxes."""
from __future__ import annotations

import numpy as np

from .config import RasterSpec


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
