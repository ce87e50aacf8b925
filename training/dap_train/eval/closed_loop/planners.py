"""The planners the closed-loop harness compares: the IDM/MOBIL expert that generated the data
(driving natively, or its own 4 s plan tracked like any other plan), constant velocity (straight
ahead, or along the current lane's centre line), DAP through the gRPC server (one PlanStream
session per episode), and a scripted planner that drives into the nearest vehicle ahead (for the
tests)."""
from __future__ import annotations

import copy
import hashlib
import math
import sys
from pathlib import Path

import numpy as np

from dap_train.data.world import mirror_xy, pose_of, wrap
from dap_train.eval.closed_loop.sim import Observation, Plan, Planner

ROOT = Path(__file__).resolve().parents[4]  # the repository: training/dap_train/eval/closed_loop/planners.py
HORIZON_STEPS, STEP_S = 8, 0.5
STREAM_TIMEOUT_S = 1800.0


class Expert(Planner):
    """highway-env's IDM/MOBIL vehicle of the scenario drives on (the data's expert)."""

    label = "expert"
    native = True


class ConstantVelocity(Planner):
    """Straight ahead along the current heading at the current speed."""

    label = "constant-velocity"

    def __init__(self, horizon_steps: int = HORIZON_STEPS, step_s: float = STEP_S):
        self.t = step_s * np.arange(1, horizon_steps + 1)

    def plan(self, obs: Observation) -> Plan:
        v = float(obs.ego_history[-1, 3])
        xyyaw = np.stack([v * self.t, np.zeros_like(self.t), np.zeros_like(self.t)], 1)
        return Plan(self.t, xyyaw, np.full_like(self.t, v))


def to_ego_frame(pose0, xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """World-frame points [T, 2] and headings [T] → [T, 3] (x, y, yaw) in the ego frame of pose0."""
    x0, y0, yaw0 = pose0
    c, s = math.cos(yaw0), math.sin(yaw0)
    d = np.asarray(xy, np.float64) - [x0, y0]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], wrap(np.asarray(yaw) - yaw0)], 1)


class LaneConstantVelocity(Planner):
    """At the current speed along the centre line of the lane the ego is on, and on along the
    lanes of its route where that lane ends (straight on past the end of the road). Distances
    are arc lengths of the centre line (highway-env's lane coordinate is not one on its sine
    lanes)."""

    label = "lane-constant-velocity"
    SAMPLE_M = 0.5

    def __init__(self, horizon_steps: int = HORIZON_STEPS, step_s: float = STEP_S):
        self.t = step_s * np.arange(1, horizon_steps + 1)

    def _centre_line(self, net, ego, reach: float) -> np.ndarray:
        """The centre line ahead of the ego's projection on its lane, in highway-env's frame."""
        index = ego.lane_index
        lane = net.get_lane(index)
        s0 = float(lane.local_coordinates(ego.position)[0])
        pts = [lane.position(s, 0.0) for s in np.arange(s0, max(lane.length, s0 + self.SAMPLE_M), self.SAMPLE_M)]
        pts.append(lane.position(max(lane.length, s0), 0.0))
        roads = {(a, b) for a in net.graph for b in net.graph[a]}
        total = float(np.hypot(*np.diff(np.array(pts), axis=0).T).sum()) if len(pts) > 1 else 0.0
        hops = 0
        while total < reach and hops < 16:
            hops += 1
            try:
                nxt = net.next_lane(index, route=list(ego.route or []), position=ego.position,
                                    np_random=np.random.RandomState(0))
            except (KeyError, ValueError, IndexError):
                break
            if nxt == index or nxt[:2] not in roads:
                break
            index, lane = nxt, net.get_lane(nxt)
            q = [lane.position(s, 0.0) for s in np.arange(0.0, lane.length, self.SAMPLE_M)] + [lane.position(lane.length, 0.0)]
            total += float(np.hypot(*np.diff(np.array([pts[-1]] + q), axis=0).T).sum())
            pts += q
        line = np.array(pts, np.float64)
        if len(line) < 2 or total < reach:  # past the end of the road: straight on
            end, h = (line[-1], float(lane.heading_at(lane.length))) if len(line) else (np.asarray(ego.position), float(ego.heading))
            line = np.concatenate([line.reshape(-1, 2), [end + (reach - total + 1.0) * np.array([math.cos(h), math.sin(h)])]])
        return line

    def plan(self, obs: Observation) -> Plan:
        ego, net = obs.world.ego, obs.world.road.network
        v = float(obs.ego_history[-1, 3])
        d = v * self.t
        line = mirror_xy(self._centre_line(net, ego, float(d[-1]) + 1.0))
        seg = np.hypot(*np.diff(line, axis=0).T)
        keep = np.concatenate([[True], seg > 1e-9])
        line = line[keep]
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(line, axis=0).T))])
        xy = np.stack([np.interp(d, arc, line[:, 0]), np.interp(d, arc, line[:, 1])], 1)
        # Headings from the centre line's direction at each point.
        ahead = np.stack([np.interp(d + 0.5, arc, line[:, 0]), np.interp(d + 0.5, arc, line[:, 1])], 1)
        behind = np.stack([np.interp(np.maximum(d - 0.5, 0.0), arc, line[:, 0]),
                           np.interp(np.maximum(d - 0.5, 0.0), arc, line[:, 1])], 1)
        yaw = np.arctan2(ahead[:, 1] - behind[:, 1], ahead[:, 0] - behind[:, 0])
        xyyaw = to_ego_frame(obs.ego_history[-1, :3], xy, yaw)
        return Plan(self.t, xyyaw, np.full_like(self.t, v))


class TrackedExpert(Planner):
    """The expert's own plan, tracked: at each tick a copy of the road near the ego (the network
    shared, the vehicles within NEAR_M copied) is stepped 4 s on at 10 Hz with the ego driven by
    highway-env's IDM/MOBIL, as the native expert drives, and the ego's poses every 0.5 s are the
    plan. The expert's lane decision carries over from one tick to the next: each copy starts
    with the target lane (and MOBIL's timer) that the previous copy had reached at the next tick."""

    label = "expert-tracked"
    NEAR_M = 120.0  # farther road users cannot reach the ego within the 4 s of a plan

    def __init__(self, horizon_steps: int = HORIZON_STEPS, step_s: float = STEP_S, sim_hz: int = 10):
        self.t = step_s * np.arange(1, horizon_steps + 1)
        self.per_step = int(round(step_s * sim_hz))
        self.dt = 1.0 / sim_hz
        self._carry = None

    def begin(self, episode_id: str) -> None:
        self._carry = None

    def plan(self, obs: Observation) -> Plan:
        road, ego = obs.world.road, obs.world.ego
        vehicles, objects = road.vehicles, road.objects
        near = lambda v: v is ego or float(np.hypot(*(v.position - ego.position))) < self.NEAR_M
        memo = {id(road.network): road.network}
        try:
            road.vehicles, road.objects = [v for v in vehicles if near(v)], [o for o in objects if near(o)]
            road2 = copy.deepcopy(road, memo)
        finally:
            road.vehicles, road.objects = vehicles, objects
        ego2 = memo[id(ego)]
        # The tracked ego's act is the tracker's (an instance attribute): the copy drives as the expert.
        ego2.__dict__.pop("act", None)
        target, timer = self._carry or (ego2.lane_index, getattr(ego2, "timer", 0.0))
        try:
            road2.network.get_lane(target)
            near_target = abs(road2.network.get_lane(target).local_coordinates(ego2.position)[1]) < 6.0
        except (KeyError, IndexError, ValueError):
            near_target = False
        ego2.target_lane_index = target if near_target else ego2.lane_index
        ego2.timer = timer
        xy, yaw, speed = [], [], []
        for i in range(len(self.t)):
            for _ in range(self.per_step):
                road2.act()
                road2.step(self.dt)
            if i == 0:
                self._carry = (ego2.target_lane_index, getattr(ego2, "timer", 0.0))
            x, y, h = pose_of(ego2)
            xy.append((x, y))
            yaw.append(h)
            speed.append(max(float(ego2.speed), 0.0))
        xyyaw = to_ego_frame(obs.ego_history[-1, :3], np.array(xy), np.array(yaw))
        return Plan(self.t, xyyaw, np.array(speed))


class Rammer(Planner):
    """Scripted: steers at the nearest vehicle ahead and accelerates at 3 m/s² (a planner that
    causes an at-fault front collision)."""

    label = "rammer"

    def __init__(self, horizon_steps: int = HORIZON_STEPS, step_s: float = STEP_S, accel: float = 3.0):
        self.t = step_s * np.arange(1, horizon_steps + 1)
        self.accel = accel

    def plan(self, obs: Observation) -> Plan:
        x, y, yaw, v = obs.ego_history[-1, :4]
        w = obs.world
        best, bd = None, float("inf")
        for o in w.road.vehicles:
            if o is w.ego:
                continue
            ox, oy, _ = pose_of(o)
            dx, dy = ox - x, oy - y
            fwd = dx * math.cos(yaw) + dy * math.sin(yaw)
            if fwd > 0 and math.hypot(dx, dy) < bd:
                best, bd = (dx, dy), math.hypot(dx, dy)
        ang = 0.0
        if best is not None:
            ang = math.atan2(best[1], best[0]) - yaw
            ang = math.atan2(math.sin(ang), math.cos(ang))
        d = v * self.t + 0.5 * self.accel * self.t ** 2
        xyyaw = np.stack([d * math.cos(ang), d * math.sin(ang), np.full_like(d, ang)], 1)
        return Plan(self.t, xyyaw, v + self.accel * self.t)


# ---------------------------------------------------------------------------------------------
# DAP over gRPC


CONNECT_FLAGS = (("--tls-ca", "ca", "DAP_CLI_TLS_CA", "PEM CA certificate(s) that verify the server (turns TLS on)"),
                 ("--tls-domain", "server_name", "DAP_CLI_TLS_DOMAIN", "name the server's certificate must carry"),
                 ("--tls-cert", "cert", "DAP_CLI_TLS_CERT", "PEM client certificate, for mutual TLS (needs --tls-key)"),
                 ("--tls-key", "key", "DAP_CLI_TLS_KEY", "PEM private key of --tls-cert"),
                 ("--token-file", "token_file", "DAP_CLI_TOKEN_FILE", "file of the bearer token"))


def dap_client():
    """The dap_client package of this checkout (clients/python). The training environment is
    keyed on requirements.txt alone and shared between checkouts, so a copy installed into it
    could belong to another checkout or an older proto; the checkout's own source is put first
    on sys.path instead (it is pure Python)."""
    src = str(ROOT / "clients" / "python")
    if src not in sys.path:
        sys.path.insert(0, src)
    import dap_client as client

    return client


def load_stubs():
    """planner_pb2, planner_pb2_grpc of proto/dap/v1/planner.proto (dap_client's committed stubs)."""
    c = dap_client()
    return c.pb, c.pb_grpc


def add_connect_args(p) -> None:
    """dap-cli's connection flags on an argparse parser (each defaults to its DAP_CLI_* variable,
    read by dap_client.Planner)."""
    g = p.add_argument_group("connection to --server: TLS and the bearer token (default: the DAP_CLI_* variables)")
    for flag, dest, var, text in CONNECT_FLAGS:
        g.add_argument(flag, dest=f"connect_{dest}", metavar="FILE" if dest != "server_name" else "NAME",
                       help=f"{text} (${var})")


def connect_options(args) -> dict:
    """The dap_client.Planner keywords of the flags add_connect_args added."""
    return {dest: getattr(args, f"connect_{dest}") for _, dest, _, _ in CONNECT_FLAGS
            if getattr(args, f"connect_{dest}", None) is not None}


def model_info(server: str, timeout: float = 30.0, connect: dict | None = None) -> dict:
    """The server's ModelInfo as a dict (the harness's record of the model); `connect` holds
    dap_client.Planner's TLS and token keywords."""
    with dap_client().Planner(server, timeout=timeout, **(connect or {})) as p:
        mi = p.wait_ready(timeout=timeout)
    r = mi.raster
    return {"name": mi.name, "version": mi.version, "history_steps": mi.history_steps,
            "horizon_steps": mi.horizon_steps, "step_seconds": mi.step_seconds, "parameters": mi.parameters,
            "precision": mi.precision or "fp32",
            "raster": {"channels": list(r.channels), "height": r.height, "width": r.width,
                       "meters_per_pixel": r.meters_per_pixel, "ego_row": r.ego_row, "ego_col": r.ego_col,
                       "orientation": "row0_front_col0_left"}}


def config_overrides() -> dict:
    """The server configuration overrides in this environment, which a server started here
    inherits: the DAP_SECTION__KEY variables and DAP_CONFIG (docs/DEPLOYMENT.md)."""
    import os

    return {k: v for k, v in sorted(os.environ.items()) if k.startswith("DAP_") and ("__" in k or k == "DAP_CONFIG")}


def start_server(model_dir: str, binary: str | None = None, timeout: float = 60.0, args: tuple = (),
                 connect: dict | None = None, precision: str | None = None):
    """Starts dap-server (default <repo>/target/release/dap-server) on free loopback ports with
    `model_dir` and the extra command-line `args` (e.g. --config FILE); returns (process,
    "127.0.0.1:PORT") once it answers GetModelInfo, asked with `connect` (dap_client.Planner's
    keywords; default: plaintext, the DAP_CLI_* variables ignored). `precision` ("fp32" or
    "int8") sets the server's `precision` key (DAP_PRECISION); None leaves it to the environment."""
    import json
    import os
    import subprocess
    import tempfile
    import time

    exe = Path(binary) if binary else ROOT / "target" / "release" / "dap-server"
    if not exe.exists():
        raise FileNotFoundError(f"{exe} is missing: build it with `cargo build --release`")
    env = dict(os.environ, **({"DAP_PRECISION": precision} if precision else {}))
    # Port 0 for both listeners, and the ports the server got read back from its ready file: a
    # port picked here and handed over could be taken by another process in between.
    with tempfile.TemporaryDirectory(prefix="dap-ready-") as tmp:
        ready = Path(tmp) / "ready.json"
        proc = subprocess.Popen([str(exe), "--addr", "127.0.0.1:0", "--metrics-addr", "127.0.0.1:0",
                                 "--ready-file", str(ready), "--model-dir", str(model_dir), *map(str, args)],
                                stdout=subprocess.DEVNULL, env=env)
        t0 = time.time()
        while not ready.exists():
            if proc.poll() is not None:
                raise RuntimeError(f"dap-server exited with status {proc.returncode} (model dir {model_dir})")
            if time.time() - t0 > timeout:
                proc.kill()
                raise RuntimeError(f"dap-server did not bind its ports in {timeout:.0f} s (no {ready})")
            time.sleep(0.05)
        addr = json.loads(ready.read_text())["addr"]
    client = dap_client()
    t0 = time.time()
    with client.Planner(addr, timeout=1.0, **(connect or {"env": False})) as p:
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"dap-server exited with status {proc.returncode} (model dir {model_dir})")
            try:
                p.model_info(timeout=1.0)
                return proc, addr
            except client.PlannerError as e:
                if time.time() - t0 > timeout:
                    proc.kill()
                    raise RuntimeError(f"dap-server did not answer in {timeout:.0f} s: {e}") from None
                time.sleep(0.2)


class DapServer(Planner):
    """DAP through the server (dap_client): one PlanStream session per episode. The first
    message carries the H-frame history, every later one the newest ego state and raster; poses
    are in the data's world frame and `t` is the simulation clock (the session frame and clock).
    `connect` holds dap_client.Planner's TLS and token keywords (default: the DAP_CLI_*
    variables). A tick the server refuses, in band or with a status, fails the episode."""

    needs_raster = True

    def __init__(self, server: str, label: str = "dap", model: str = "", skip_post_tuning: bool = False,
                 return_bev_forecast: bool = False, decode_bev_forecast: bool = False, timeout_s: float = 30.0,
                 num_samples: int = 0, temperature: float = 0.0, top_k: int = 0, top_p: float = 0.0,
                 action_decode: str | None = None, connect: dict | None = None):
        client = dap_client()
        self.pb, self.obs = client.pb, client.observations
        self.label = label
        self.model = model
        self.skip_post_tuning = skip_post_tuning
        self.return_bev_forecast = return_bev_forecast or decode_bev_forecast
        self.decode_bev_forecast = decode_bev_forecast
        self.timeout_s = timeout_s
        self.sampling = dict(num_samples=num_samples, temperature=temperature, top_k=top_k, top_p=top_p)
        # The greedy action rule asked for ("argmax", "expected"; None: the model's own).
        rules = {None: None, "argmax": self.pb.ACTION_DECODE_ARGMAX, "expected": self.pb.ACTION_DECODE_EXPECTED}
        if action_decode not in rules:
            raise ValueError(f"action_decode {action_decode!r}: expected argmax or expected")
        self.action_decode = rules[action_decode]
        self.client = client.Planner(server, timeout=timeout_s, **(connect or {}))
        self.client.wait_ready(timeout=timeout_s)
        self._session = None

    def begin(self, episode_id: str) -> None:
        self.episode_id = episode_id
        self._tick = 0
        self._seed = int.from_bytes(hashlib.sha256(episode_id.encode()).digest()[:6], "little")
        self._first = True
        # A deadline on the whole session, so that a stuck server fails the episode, not the run.
        self._session = self.client.session(timeout=STREAM_TIMEOUT_S)

    def _ego(self, row, t: float):
        return self.obs.ego_state(row[0], row[1], row[2], t, row[3], row[4])

    def _raster(self, r: np.ndarray):
        return self.obs.bev_raster(np.ascontiguousarray(r, np.uint8))

    def plan(self, obs: Observation) -> Plan:
        pb = self.pb
        n = len(obs.ego_history)
        if self._first:
            times = [obs.t - STEP_S * (n - 1 - i) for i in range(n)]
            egos = [self._ego(r, t) for r, t in zip(obs.ego_history, times)]
            bevs = [self._raster(r) for r in obs.bev_history]
            self._first = False
        else:
            egos = [self._ego(obs.ego_history[-1], obs.t)]
            bevs = [self._raster(obs.bev_history[-1])]
        self._tick += 1
        sampling = None
        if self.sampling["num_samples"] > 1 or self.sampling["temperature"] > 0 or self.action_decode is not None:
            # A seed per episode and tick: reproducible, and not the same draw at every tick.
            sampling = pb.SamplingOptions(seed=self._seed * 1000 + self._tick, **self.sampling,
                                          action_decode=self.action_decode or pb.ACTION_DECODE_MODEL_DEFAULT)
        resp = self._session.tick(scene_id=self.episode_id, command=int(obs.command), ego_history=egos,
                                  bev_history=bevs, skip_post_tuning=self.skip_post_tuning, model=self.model,
                                  sampling=sampling, return_bev_forecast=self.return_bev_forecast,
                                  decode_bev_forecast=self.decode_bev_forecast)
        pts = resp.trajectory.points
        t = np.array([p.t for p in pts])
        xyyaw = np.array([[p.pose.x, p.pose.y, p.pose.yaw] for p in pts]).reshape(-1, 3)
        speed = np.array([p.speed for p in pts])
        extra = {"server_ms": round(1e3 * resp.timing.total_s, 3)}
        if self.return_bev_forecast:
            extra["bev_forecast"] = [list(f.tokens) for f in resp.bev_forecast]
        if self.decode_bev_forecast:
            extra["bev_forecast_raster"] = [
                np.frombuffer(f.raster.data, np.uint8).reshape(f.raster.channels, f.raster.height, f.raster.width)
                for f in resp.bev_forecast]
        return Plan(t, xyyaw, speed, extra)

    def end(self) -> None:
        if self._session is not None:
            self._session.close()
        self._session = None

    def close(self) -> None:
        self.client.close()


PLANNERS = ("expert", "expert-tracked", "cv", "lane-cv", "dap", "rammer")


def make_planner(kind: str, server: str | None = None, label: str | None = None, model: str = "",
                 skip_post_tuning: bool = False, connect: dict | None = None, **sampling) -> Planner:
    if kind == "expert":
        p = Expert()
    elif kind == "expert-tracked":
        p = TrackedExpert()
    elif kind in ("cv", "constant-velocity"):
        p = ConstantVelocity()
    elif kind in ("lane-cv", "lane-constant-velocity"):
        p = LaneConstantVelocity()
    elif kind == "rammer":
        p = Rammer()
    elif kind == "dap":
        if not server:
            raise ValueError("the dap planner needs --server HOST:PORT")
        p = DapServer(server, label=label or "dap", model=model, skip_post_tuning=skip_post_tuning, connect=connect,
                      **sampling)
    else:
        raise ValueError(f"unknown planner {kind!r}: {', '.join(PLANNERS)}")
    if label:
        p.label = label
    return p

