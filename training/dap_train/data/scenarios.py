"""The four scenario families on highway-env: the road and initial traffic come from the
simulator's own environments, the ego is replaced by an IDM/MOBIL expert
(highway_env.vehicle.behavior.IDMVehicle) that follows a planned route, and every other road
user is highway-env's IDM vehicle. Everything random is drawn from the episode seed."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from highway_env.envs.highway_env import HighwayEnv
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.envs.merge_env import MergeGenericEnv
from highway_env.envs.roundabout_env import RoundaboutGenericEnv
from highway_env.vehicle.behavior import IDMVehicle

SIM_HZ = 10  # simulation frequency; divides evenly by the 2 Hz log
LOG_HZ = 2
FAMILIES = ("highway", "merge", "intersection", "roundabout")
# Log frames between consecutive samples of an episode. Highway episodes are long and change
# slowly, junction episodes are short and every second of a turn differs: with these strides
# the four families give similar numbers of samples per episode.
FAMILY_STRIDE = {"highway": 3, "merge": 2, "intersection": 1, "roundabout": 1}

# highway-env's IntersectionEnv rewrites IDMVehicle's class attributes when it builds traffic;
# they are restored before every episode so that an episode does not depend on the ones a
# worker ran before it.
_IDM_DEFAULTS = {k: getattr(IDMVehicle, k) for k in ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN")}


@dataclass
class Episode:
    family: str
    seed: int
    env: object
    ego: IDMVehicle
    duration_s: float
    # Called at 2 Hz before the simulation steps (spawning, clearing), with the sim time.
    hook: Callable[[float], None] = lambda t: None
    # True once the ego has driven far enough along its route that the road ahead runs out.
    finished: Callable[[], bool] = lambda: False
    info: dict = field(default_factory=dict)


def _base_config(**kw) -> dict:
    return {"simulation_frequency": SIM_HZ, "policy_frequency": LOG_HZ, "offscreen_rendering": True,
            "neighbour_vehicles_connected_lanes": True, **kw}


def _make_ego(road, lane_index, longitudinal: float, speed: float, target_speed: float,
              destination: str | None) -> IDMVehicle:
    lane = road.network.get_lane(lane_index)
    ego = IDMVehicle(road, lane.position(longitudinal, 0.0), lane.heading_at(longitudinal), speed,
                     target_speed=target_speed)
    if destination is not None:
        ego.plan_route_to(destination)
    else:
        ego.route = [ego.lane_index]
    # A route head with a fixed lane makes MOBIL refuse every lane change on that road; the
    # expert may change lanes wherever the route allows, so the head names the road only.
    ego.route[0] = (ego.route[0][0], ego.route[0][1], None)
    return ego


def _install_ego(env, ego: IDMVehicle, replace=None, clear_radius: float = 0.0) -> None:
    road = env.road
    if replace is not None and replace in road.vehicles:
        road.vehicles.remove(replace)
    road.vehicles = [v for v in road.vehicles
                     if np.linalg.norm(v.position - ego.position) >= clear_radius]
    road.vehicles.append(ego)
    env.controlled_vehicles = [ego]


def _on_lane_end(ego, margin: float) -> bool:
    """The ego is within `margin` of the end of a lane that no road continues."""
    _from, _to, _ = ego.lane_index
    if _to in ego.road.network.graph:
        return False
    s, _ = ego.lane.local_coordinates(ego.position)
    return s > ego.lane.length - margin


def _highway(seed: int, rng: np.random.Generator) -> Episode:
    lanes = int(rng.integers(3, 6))
    env = HighwayEnv(config=_base_config(lanes_count=lanes, vehicles_count=int(rng.integers(26, 36)),
                                         vehicles_density=float(rng.uniform(1.2, 2.2)), ego_spacing=1.5))
    env.reset(seed=seed)
    road = env.road
    # highway-env puts its ego behind all traffic; the expert takes the place of one of the
    # vehicles a little way into the queue, so that there is traffic behind it too.
    others = sorted((v for v in road.vehicles if v is not env.vehicle), key=lambda v: v.position[0])
    host = others[int(rng.integers(4, min(10, len(others))))]
    road.vehicles.remove(env.vehicle)
    ego = _make_ego(road, host.lane_index, host.lane.local_coordinates(host.position)[0],
                    speed=float(host.speed), target_speed=float(rng.uniform(24.0, 30.0)), destination=None)
    _install_ego(env, ego, replace=host)
    ahead = 600.0

    def hook(t: float) -> None:
        # Traffic far behind the ego can never reach the logged area again; dropping it keeps
        # the O(N²) neighbour search of highway-env cheap.
        road.vehicles = [v for v in road.vehicles if v is ego or -150.0 < v.position[0] - ego.position[0] < ahead]

    return Episode("highway", seed, env, ego, duration_s=float(rng.uniform(34.0, 44.0)), hook=hook,
                   info={"lanes": lanes})


def _merge(seed: int, rng: np.random.Generator) -> Episode:
    lanes = int(rng.integers(2, 4))
    before, parallel = float(rng.uniform(150, 220)), float(rng.uniform(80, 120))
    env = MergeGenericEnv(config=_base_config(lanes_count=lanes, vehicles_count=int(rng.integers(8, 15)),
                                              before_merge_length=before, converge_merge_length=80.0,
                                              parallel_merge_length=parallel, after_merge_length=300.0))
    env.reset(seed=seed)
    road = env.road
    on_ramp = bool(rng.uniform() < 0.5)
    old = env.vehicle
    # The simulator's own ego becomes an ordinary IDM vehicle at its place.
    stand_in = IDMVehicle(road, old.position.copy(), old.heading, old.speed)
    stand_in.randomize_behavior()
    road.vehicles[road.vehicles.index(old)] = stand_in
    if on_ramp:
        ego = _make_ego(road, ("j", "k", 0), float(rng.uniform(20, 90)), speed=float(rng.uniform(18, 24)),
                        target_speed=float(rng.uniform(26, 30)), destination="d")
    else:
        lane = int(rng.integers(0, lanes))
        ego = _make_ego(road, ("a", "b", lane), float(rng.uniform(40, 120)), speed=float(rng.uniform(22, 28)),
                        target_speed=float(rng.uniform(25, 30)), destination="d")
    _install_ego(env, ego, clear_radius=12.0)
    return Episode("merge", seed, env, ego, duration_s=40.0, finished=lambda: _on_lane_end(ego, 60.0),
                   info={"lanes": lanes, "on_ramp": on_ramp})


def _intersection(seed: int, rng: np.random.Generator) -> Episode:
    env = IntersectionEnv(config=_base_config(initial_vehicle_count=int(rng.integers(6, 14)), destination=None))
    env.reset(seed=seed)
    corner = int(rng.integers(0, 4))
    # Left, straight and right each a third of the time (which is which follows from the
    # road geometry; the command is derived from the route, see command.py).
    exit_corner = (corner + int(rng.integers(1, 4))) % 4
    ego = _make_ego(env.road, (f"o{corner}", f"ir{corner}", 0), float(rng.uniform(25, 75)),
                    speed=float(rng.uniform(5, 9)), target_speed=10.0, destination=f"o{exit_corner}")
    _install_ego(env, ego, replace=env.vehicle, clear_radius=15.0)
    spawn_p = float(rng.uniform(0.3, 0.8))

    def hook(t: float) -> None:
        env._clear_vehicles()
        if round(t * LOG_HZ) % LOG_HZ == 0:  # once a second, as the environment itself does
            env._spawn_vehicle(spawn_probability=spawn_p)

    def finished() -> bool:
        _from, _to, _ = ego.lane_index
        return _from.startswith("il") and _to.startswith("o") and ego.lane.local_coordinates(ego.position)[0] > 50.0

    return Episode("intersection", seed, env, ego, duration_s=35.0, hook=hook, finished=finished,
                   info={"from": corner, "to": exit_corner, "spawn_probability": spawn_p})


_ROUNDABOUT_ARMS = ("s", "e", "n", "w")


def _roundabout(seed: int, rng: np.random.Generator) -> Episode:
    env = RoundaboutGenericEnv(config=_base_config(roundabout_radius=float(rng.choice([20.0, 24.0, 28.0])),
                                                   vehicles_count=int(rng.integers(6, 13))))
    env.reset(seed=seed)
    road = env.road
    arm = int(rng.integers(0, 4))
    out = (arm + int(rng.integers(1, 4))) % 4
    a, o = _ROUNDABOUT_ARMS[arm], _ROUNDABOUT_ARMS[out]
    entry = (f"{a}er", f"{a}es", 0)
    length = road.network.get_lane(entry).length
    ego = _make_ego(road, entry, float(rng.uniform(10, 0.7 * length)), speed=float(rng.uniform(8, 12)),
                    target_speed=float(rng.uniform(10, 14)), destination=f"{o}xr")
    _install_ego(env, ego, replace=env.vehicle, clear_radius=12.0)
    spawn_p = float(rng.uniform(0.3, 0.7))
    others_type = IDMVehicle

    def hook(t: float) -> None:
        # Vehicles that reached the end of an exit road leave.
        keep = []
        for v in road.vehicles:
            _from, _to, _ = v.lane_index
            if v is not ego and _to.endswith("xr") and v.lane.local_coordinates(v.position)[0] > v.lane.length - 10:
                continue
            keep.append(v)
        road.vehicles = keep
        if round(t * LOG_HZ) % LOG_HZ or env.np_random.uniform() > spawn_p:
            return
        arms = _ROUNDABOUT_ARMS
        i = int(env.np_random.integers(0, 4))
        lane_index = (f"{arms[i]}er", f"{arms[i]}es", 0)
        v = others_type.make_on_lane(road, lane_index, longitudinal=float(env.np_random.uniform(0, 10)),
                                     speed=float(12 + 2 * env.np_random.normal()))
        if any(np.linalg.norm(w.position - v.position) < 15 for w in road.vehicles):
            return
        v.plan_route_to(f"{arms[(i + int(env.np_random.integers(1, 4))) % 4]}xr")
        v.randomize_behavior()
        road.vehicles.append(v)

    def finished() -> bool:
        _from, _to, _ = ego.lane_index
        return _to.endswith("xr") and ego.lane.local_coordinates(ego.position)[0] > 40.0

    return Episode("roundabout", seed, env, ego, duration_s=45.0, hook=hook, finished=finished,
                   info={"from": a, "to": o, "spawn_probability": spawn_p})


_BUILDERS = {"highway": _highway, "merge": _merge, "intersection": _intersection, "roundabout": _roundabout}


def make_episode(family: str, seed: int) -> Episode:
    if family not in _BUILDERS:
        raise ValueError(f"unknown scenario family {family!r}, expected one of {FAMILIES}")
    for k, v in _IDM_DEFAULTS.items():
        setattr(IDMVehicle, k, v)
    # Our own draws come from a generator keyed by (seed, family); highway-env's come from
    # env.reset(seed=seed). Both are fixed by the seed.
    rng = np.random.default_rng([seed, FAMILIES.index(family)])
    return _BUILDERS[family](seed, rng)
