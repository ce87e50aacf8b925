"""Small procedural road scenes for the committed fixtures: a multi-lane road (straight or
gently curved), IDM-free constant-speed traffic and an ego with a smooth history. Enough to
exercise the whole request path; the training data come from highway-env."""
from __future__ import annotations

import numpy as np

from dap_train.config import ModelConfig
from dap_train.data.raster import render
from dap_train.model.decode import Scene

LANE_W = 4.0
EGO_BOX = (4.5, 1.9)


def _arc(start_y: float, radius: float, length: float, n: int = 60) -> np.ndarray:
    s = np.linspace(-80.0, length, n)
    if abs(radius) > 1e6:
        return np.stack([s, np.full_like(s, start_y)], 1)
    th = s / radius
    r = radius - start_y
    return np.stack([r * np.sin(th), radius - r * np.cos(th)], 1)


def make_scene(cfg: ModelConfig, seed: int) -> tuple[Scene, dict]:
    rng = np.random.default_rng(seed)
    n_lanes = int(rng.integers(2, 5))
    ego_lane = int(rng.integers(0, n_lanes))
    radius = float(rng.choice([1e9, 1e9, 300.0, -300.0, 150.0]))
    speed = float(rng.uniform(3.0, 28.0))
    accel = float(rng.uniform(-1.0, 1.0))
    command = int(rng.integers(0, 4))
    lanes_y = [(i - ego_lane) * LANE_W for i in range(n_lanes)]
    centres = [_arc(y, radius, 250.0) for y in lanes_y]
    dividers = [_arc(y + LANE_W / 2, radius, 250.0) for y in lanes_y] + [_arc(lanes_y[0] - LANE_W / 2, radius, 250.0)]
    others = []
    for _ in range(int(rng.integers(2, 8))):
        others.append((float(rng.uniform(-30, 110)), int(rng.integers(0, n_lanes)), float(rng.uniform(5, 30))))
    H, dt = cfg.history_steps, cfg.dt_s
    times = [(-(H - 1) + i) * dt for i in range(H)]

    def on_road(s: float, lane: int) -> tuple[float, float, float]:
        y0 = lanes_y[lane]
        if abs(radius) > 1e6:
            return s, y0, 0.0
        r = radius - y0
        th = s / r if abs(r) > 1e-6 else 0.0
        return r * np.sin(th), radius - r * np.cos(th), th

    poses_w, speeds, frames = [], [], []
    for t in times:
        s_e = speed * t + 0.5 * accel * t * t
        poses_w.append(on_road(s_e, ego_lane))
        speeds.append(max(speed + accel * t, 0.0))
    cur = poses_w[-1]
    for t, ego_w in zip(times, poses_w):
        boxes = []
        for s0, lane, v in others:
            ox, oy, oyaw = on_road(s0 + v * t, lane)
            boxes.append((ox, oy, oyaw, 4.5, 1.9))
        frames.append(render(cfg.raster, ego_w, centres, LANE_W, dividers, boxes, EGO_BOX))
    # History poses in the ego frame at t = 0.
    c, s = np.cos(cur[2]), np.sin(cur[2])
    poses = []
    for px, py, pyaw in poses_w:
        dx, dy = px - cur[0], py - cur[1]
        yaw = (pyaw - cur[2] + np.pi) % (2 * np.pi) - np.pi
        poses.append((c * dx + s * dy, -s * dx + c * dy, yaw))
    future = []
    for k in range(1, cfg.horizon_steps + 1):
        t = k * dt
        v_t = max(speed + accel * t, 0.0)
        # Constant acceleration until standstill.
        t_stop = -speed / accel if accel < 0 else np.inf
        tt = min(t, t_stop)
        px, py, pyaw = on_road(speed * tt + 0.5 * accel * tt * tt, ego_lane)
        dx, dy = px - cur[0], py - cur[1]
        future.append((c * dx + s * dy, -s * dx + c * dy, (pyaw - cur[2] + np.pi) % (2 * np.pi) - np.pi, v_t))
    scene = Scene(command=command, poses=np.array(poses), speeds=np.array(speeds), bev=np.stack(frames))
    meta = {"seed": seed, "times": times, "accel": accel, "lanes": n_lanes, "radius": radius,
            "future": np.array(future)}
    return scene, meta
