"""Runs one seeded episode at SIM_HZ, logs it at 2 Hz and cuts it into samples: H history
frames and T future frames per sample, consecutive samples `stride` log frames apart."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dap_train.config import ModelConfig
from dap_train.data.command import route_command
from dap_train.data.geometry import clip_to_disc, point_on_lanes, poses_to_frame, to_frame
from dap_train.data.raster import MapLayers, render_layers
from dap_train.data.sample import Lane, SceneSample
from dap_train.data.scenarios import FAMILY_STRIDE, LOG_HZ, SIM_HZ, make_episode
from dap_train.data.world import KIND_NAMES, extract_lanes, painted_lines, pose_of, snapshot

WARMUP_S = 1.0  # simulated before the first logged frame, so that IDM states settle
LANE_RADIUS_M = 150.0  # lanes are cropped to this disc around the ego at t = 0 (4 s at 30 m/s + margin)
AGENT_RADIUS_M = 150.0  # agents closer than this to the ego at any step of a sample are kept
HIGHWAY_ENV_VERSION = "1.12.1"


@dataclass
class Frame:
    t: float
    ego: np.ndarray  # world x, y, yaw, speed, acceleration
    agents: np.ndarray  # [N,8] world.snapshot rows
    command: int
    lateral_m: float
    turn_rad: float
    ok: bool  # not crashed and on the drivable area
    bev: np.ndarray  # [C,h,w] in this frame's ego frame


@dataclass
class LoggedEpisode:
    family: str
    seed: int
    lanes: list  # world.LaneGeom
    frames: list[Frame]
    ego_length: float
    ego_width: float
    info: dict


def log_frame(cfg: ModelConfig, road, ego, layers: MapLayers, centres, widths, counter: list[int], t: float) -> Frame:
    """The logged frame of the ego's state at sim time t: pose, speed, acceleration, every other
    road user, the route command, whether it is on the lanes, and its raster."""
    x, y, yaw = pose_of(ego)
    agents = snapshot(road, ego, counter)
    cmd, lat, turn = route_command(ego)
    ok = not ego.crashed and point_on_lanes(np.array([x, y]), centres, widths)
    bev = render_layers(cfg.raster, (x, y, yaw), layers, agents[:, 2:7], (float(ego.LENGTH), float(ego.WIDTH)))
    acc = float(ego.action.get("acceleration", 0.0)) if isinstance(ego.action, dict) else 0.0
    return Frame(t, np.array([x, y, yaw, max(float(ego.speed), 0.0), acc]), agents, cmd, lat, turn, ok, bev)


def run_episode(cfg: ModelConfig, family: str, seed: int, profile: str = "v1") -> LoggedEpisode:
    ep = make_episode(family, seed, profile)
    road, ego = ep.env.road, ep.ego
    lanes = extract_lanes(road.network)
    layers = MapLayers([ln.centre for ln in lanes], [ln.width for ln in lanes], painted_lines(lanes))
    centres, widths = [ln.centre for ln in lanes], [ln.width for ln in lanes]
    per_log = SIM_HZ // LOG_HZ
    dt = 1.0 / SIM_HZ
    warm = int(round(WARMUP_S * SIM_HZ))
    total = warm + int(round(ep.duration_s * SIM_HZ))
    counter = [0]
    frames: list[Frame] = []
    ego_box = (float(ego.LENGTH), float(ego.WIDTH))
    for k in range(total + 1):
        t = k * dt
        if k >= warm and (k - warm) % per_log == 0:
            frames.append(log_frame(cfg, road, ego, layers, centres, widths, counter, t))
            if not frames[-1].ok or ep.finished():
                break
        if k % per_log == 0:
            ep.hook(t)
        road.act()
        road.step(dt)
    ep.env.close()
    return LoggedEpisode(family, seed, lanes, frames, ego_box[0], ego_box[1], {**ep.info})


def _lanes_in_frame(lanes, pose, radius: float) -> list[Lane]:
    out = []
    c = np.asarray(pose[:2], np.float64)
    for ln in lanes:
        for centre, (left, right) in clip_to_disc(ln.centre, [ln.left, ln.right], c, radius):
            f = lambda q: to_frame(q, pose).astype(np.float32)
            out.append(Lane(ln.id, ln.width, ln.left_type, ln.right_type, f(centre), f(left), f(right)))
    return out


def samples_from_episode(cfg: ModelConfig, ep: LoggedEpisode, split: str, stride: int | None = None) -> list[SceneSample]:
    H, T = cfg.history_steps, cfg.horizon_steps
    stride = stride or FAMILY_STRIDE[ep.family]
    n = H + T
    out = []
    for i in range(0, len(ep.frames) - n + 1, stride):
        fr = ep.frames[i:i + n]
        if not all(f.ok for f in fr):
            continue
        now = fr[H - 1]
        pose0 = now.ego[:3]
        ego = np.concatenate([poses_to_frame(np.stack([f.ego[:3] for f in fr]), pose0),
                              np.stack([f.ego[3:5] for f in fr])], 1)
        ego[H - 1, :3] = 0.0  # exactly the origin (the frame change leaves ~1e-16)
        # Agents near the ego at any step, in order of first appearance.
        ids: dict[int, int] = {}
        for f in fr:
            near = np.hypot(f.agents[:, 2] - f.ego[0], f.agents[:, 3] - f.ego[1]) <= AGENT_RADIUS_M
            for a in f.agents[near, 0].astype(int):
                ids.setdefault(int(a), len(ids))
        boxes = np.full((n, len(ids), 6), np.nan, np.float32)
        kinds = ["vehicle"] * len(ids)
        for k, f in enumerate(fr):
            for row in f.agents:
                j = ids.get(int(row[0]))
                if j is None:
                    continue
                xyyaw = poses_to_frame(row[2:5], pose0)
                boxes[k, j] = (xyyaw[0], xyyaw[1], xyyaw[2], row[5], row[6], row[7])
                kinds[j] = KIND_NAMES[int(row[1])]
        t0 = now.t - WARMUP_S
        out.append(SceneSample(
            scene_id=f"{ep.family}-{split}-s{ep.seed}-t{int(round(now.t * 10)):04d}",
            family=ep.family, split=split, seed=ep.seed, command=int(now.command), t0_s=round(now.t, 3),
            dt_s=cfg.dt_s, history=ego[:H].astype(np.float32), future=ego[H:].astype(np.float32),
            bev=np.stack([f.bev for f in fr[:H]]), bev_future=np.stack([f.bev for f in fr[H:]]),
            agent_ids=np.array(list(ids), np.int32), agent_kinds=kinds, agents=boxes,
            agent_valid=~np.isnan(boxes[..., 0]), lanes=_lanes_in_frame(ep.lanes, pose0, LANE_RADIUS_M),
            ego_length=ep.ego_length, ego_width=ep.ego_width, raster=cfg.raster,
            source={"simulator": f"highway-env {HIGHWAY_ENV_VERSION}", "sim_hz": SIM_HZ, "log_hz": LOG_HZ,
                    "route_lateral_m": round(float(now.lateral_m), 3),
                    "route_turn_deg": round(float(np.degrees(now.turn_rad)), 2), "episode_time_s": round(t0, 3),
                    **ep.info}))
    return out


def generate_episode(cfg: ModelConfig, family: str, seed: int, split: str, stride: int | None = None,
                     profile: str = "v1") -> list[SceneSample]:
    return samples_from_episode(cfg, run_episode(cfg, family, seed, profile), split, stride)
