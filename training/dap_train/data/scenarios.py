"""The scenario families on highway-env: the road and initial traffic come from the simulator's
own environments, the ego is replaced by an IDM/MOBIL expert
(highway_env.vehicle.behavior.IDMVehicle) that follows a planned route, and every other road
user is one of highway-env's rule-based drivers. Everything random is drawn from the episode
seed.

Two traffic profiles: `v1`, the data of dap-small (the four FAMILIES, IDM traffic with
randomised δ), and `v2`, which also draws per episode the drivers' temperament (highway-env's
IDM with randomised δ, AggressiveVehicle or DefensiveVehicle), wider lane counts and traffic
densities. The families racetrack and u_turn add layouts; exit is kept out of training data
(HELD_OUT_FAMILIES) and measures generalisation in closed loop."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from highway_env.envs.exit_env import ExitEnv
from highway_env.envs.highway_env import HighwayEnv
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.envs.merge_env import MergeGenericEnv
from highway_env.envs.racetrack_env import RacetrackEnv
from highway_env.envs.roundabout_env import RoundaboutGenericEnv
from highway_env.envs.u_turn_env import UTurnEnv
from highway_env.vehicle.behavior import AggressiveVehicle, DefensiveVehicle, IDMVehicle

SIM_HZ = 10  # simulation frequency; divides evenly by the 2 Hz log
LOG_HZ = 2
FAMILIES = ("highway", "merge", "intersection", "roundabout")  # the default (v1) families
ALL_FAMILIES = FAMILIES + ("racetrack", "u_turn", "exit")
V2_TRAIN_FAMILIES = FAMILIES + ("racetrack", "u_turn")
HELD_OUT_FAMILIES = ("exit",)  # never in v2 training data; scored in closed loop
PROFILES = ("v1", "v2")
# v2 traffic temperaments and their probabilities.
DRIVERS = {"idm": (IDMVehicle, 0.5), "aggressive": (AggressiveVehicle, 0.25), "defensive": (DefensiveVehicle, 0.25)}
# Log frames between consecutive samples of an episode. Highway episodes are long and change
# slowly, junction episodes are short and every second of a turn differs: with these strides
# the four families give similar numbers of samples per episode.
FAMILY_STRIDE = {"highway": 3, "merge": 2, "intersection": 1, "roundabout": 1, "racetrack": 2, "u_turn": 2,
                 "exit": 2}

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


@dataclass(frozen=True)
class Traffic:
    """What the profile draws for the other road users of one episode."""
    profile: str
    drivers: str  # a key of DRIVERS
    cls: type

    @property
    def path(self) -> str:
        return f"{self.cls.__module__}.{self.cls.__name__}"

    def config(self) -> dict:
        """The environment config entries that make its own traffic of this temperament."""
        return {} if self.profile == "v1" else {"other_vehicles_type": self.path}

    def make(self, vehicle: IDMVehicle) -> IDMVehicle:
        """`vehicle`'s behaviour randomised as highway-env does (δ for IDM, the linear gains for
        the others)."""
        vehicle.randomize_behavior()
        return vehicle


def _draw_traffic(profile: str, rng: np.random.Generator) -> Traffic:
    if profile == "v1":
        return Traffic("v1", "idm", IDMVehicle)
    names = list(DRIVERS)
    k = int(rng.choice(len(names), p=[DRIVERS[n][1] for n in names]))
    return Traffic(profile, names[k], DRIVERS[names[k]][0])


def _replace_with(road, old, traffic: Traffic):
    """`old` replaced on the road by a driver of the episode's temperament, at its place."""
    new = traffic.make(traffic.cls(road, old.position.copy(), old.heading, old.speed,
                                   target_speed=getattr(old, "target_speed", None),
                                   route=getattr(old, "route", None)))
    road.vehicles[road.vehicles.index(old)] = new
    return new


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


def _highway(seed: int, rng: np.random.Generator, traffic: Traffic) -> Episode:
    if traffic.profile == "v1":
        lanes = int(rng.integers(3, 6))
        count, density = int(rng.integers(26, 36)), float(rng.uniform(1.2, 2.2))
    else:
        lanes = int(rng.integers(2, 6))
        count, density = int(rng.integers(18, 41)), float(rng.uniform(0.7, 2.5))
    env = HighwayEnv(config=_base_config(lanes_count=lanes, vehicles_count=count, vehicles_density=density,
                                         ego_spacing=1.5, **traffic.config()))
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
                   info={"lanes": lanes, **_traffic_info(traffic, density)})


def _merge(seed: int, rng: np.random.Generator, traffic: Traffic) -> Episode:
    lanes = int(rng.integers(2, 4))
    before, parallel = float(rng.uniform(150, 220)), float(rng.uniform(80, 120))
    count = int(rng.integers(8, 15))
    if traffic.profile != "v1":
        count = int(rng.integers(5, 19))
    env = MergeGenericEnv(config=_base_config(lanes_count=lanes, vehicles_count=count,
                                              before_merge_length=before, converge_merge_length=80.0,
                                              parallel_merge_length=parallel, after_merge_length=300.0,
                                              **traffic.config()))
    env.reset(seed=seed)
    road = env.road
    on_ramp = bool(rng.uniform() < 0.5)
    old = env.vehicle
    # The simulator's own ego becomes an ordinary IDM vehicle at its place.
    stand_in = traffic.cls(road, old.position.copy(), old.heading, old.speed)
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
                   info={"lanes": lanes, "on_ramp": on_ramp, **_traffic_info(traffic, count)})


def _intersection(seed: int, rng: np.random.Generator, traffic: Traffic) -> Episode:
    count = int(rng.integers(6, 14))
    env = IntersectionEnv(config=_base_config(initial_vehicle_count=count, destination=None, **traffic.config()))
    env.reset(seed=seed)
    corner = int(rng.integers(0, 4))
    # Left, straight and right each a third of the time (which is which follows from the
    # road geometry; the command is derived from the route, see command.py).
    exit_corner = (corner + int(rng.integers(1, 4))) % 4
    ego = _make_ego(env.road, (f"o{corner}", f"ir{corner}", 0), float(rng.uniform(25, 75)),
                    speed=float(rng.uniform(5, 9)), target_speed=10.0, destination=f"o{exit_corner}")
    _install_ego(env, ego, replace=env.vehicle, clear_radius=15.0)
    spawn_p = float(rng.uniform(0.3, 0.8) if traffic.profile == "v1" else rng.uniform(0.2, 0.95))

    def hook(t: float) -> None:
        env._clear_vehicles()
        if round(t * LOG_HZ) % LOG_HZ == 0:  # once a second, as the environment itself does
            env._spawn_vehicle(spawn_probability=spawn_p)

    def finished() -> bool:
        _from, _to, _ = ego.lane_index
        return _from.startswith("il") and _to.startswith("o") and ego.lane.local_coordinates(ego.position)[0] > 50.0

    return Episode("intersection", seed, env, ego, duration_s=35.0, hook=hook, finished=finished,
                   info={"from": corner, "to": exit_corner, "spawn_probability": spawn_p,
                         **_traffic_info(traffic, count)})


_ROUNDABOUT_ARMS = ("s", "e", "n", "w")


def _roundabout(seed: int, rng: np.random.Generator, traffic: Traffic) -> Episode:
    radius = float(rng.choice([20.0, 24.0, 28.0]))
    count = int(rng.integers(6, 13))
    env = RoundaboutGenericEnv(config=_base_config(roundabout_radius=radius, vehicles_count=count,
                                                   **traffic.config()))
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
    spawn_p = float(rng.uniform(0.3, 0.7) if traffic.profile == "v1" else rng.uniform(0.2, 0.9))
    others_type = traffic.cls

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
                   info={"from": a, "to": o, "spawn_probability": spawn_p, **_traffic_info(traffic, count)})


def _racetrack(seed: int, rng: np.random.Generator, traffic: Traffic) -> Episode:
    """highway-env's racetrack: a closed two-lane circuit of 5 m lanes with bends of 15–25 m
    radius and a 10 m/s limit. The expert drives most of a lap (to node i)."""
    count = int(rng.integers(2, 9))
    env = RacetrackEnv(config=_base_config(other_vehicles=count, **traffic.config()))
    env.reset(seed=seed)
    road = env.road
    # Its own traffic is IDM; every other vehicle takes the episode's temperament.
    for v in [v for v in road.vehicles if v is not env.vehicle]:
        _replace_with(road, v, traffic)
    ego = _make_ego(road, ("a", "b", int(rng.integers(0, 2))), float(rng.uniform(5, 40)),
                    speed=float(rng.uniform(6, 10)), target_speed=float(rng.uniform(9, 12)), destination="i")
    _install_ego(env, ego, replace=env.vehicle, clear_radius=12.0)
    return Episode("racetrack", seed, env, ego, duration_s=float(rng.uniform(25.0, 34.0)),
                   finished=lambda: ego.lane_index[:2] == ("h", "i"), info=_traffic_info(traffic, count))


def _u_turn(seed: int, rng: np.random.Generator, traffic: Traffic) -> Episode:
    """highway-env's u-turn road: two lanes, 128 m straight, a half circle, 128 m back."""
    env = UTurnEnv(config=_base_config(**traffic.config()))  # its traffic takes other_vehicles_type
    env.reset(seed=seed)
    road = env.road
    ego = _make_ego(road, ("a", "b", int(rng.integers(0, 2))), float(rng.uniform(0, 40)),
                    speed=float(rng.uniform(8, 14)), target_speed=float(rng.uniform(12, 16)), destination="d")
    _install_ego(env, ego, replace=env.vehicle, clear_radius=12.0)
    return Episode("u_turn", seed, env, ego, duration_s=30.0,
                   finished=lambda: ego.lane_index[:2] == ("c", "d") and ego.lane.local_coordinates(ego.position)[0] > 60.0,
                   info={"vehicles": len(road.vehicles) - 1, **_traffic_info(traffic, None)})


def _exit(seed: int, rng: np.random.Generator, traffic: Traffic) -> Episode:
    """highway-env's exit road: a straight highway whose extra rightmost lane leads to a 150 m
    radius exit ramp. Half the episodes the expert takes the exit, half it drives through."""
    lanes = int(rng.integers(2, 5))
    count, density = int(rng.integers(10, 25)), float(rng.uniform(0.8, 2.0))
    env = ExitEnv(config=_base_config(lanes_count=lanes, vehicles_count=count, vehicles_density=density,
                                      **traffic.config()))
    env.reset(seed=seed)
    road = env.road
    take_exit = bool(rng.uniform() < 0.5)
    lane = lanes - 1 if take_exit else int(rng.integers(0, lanes))
    ego = _make_ego(road, ("0", "1", lane), float(rng.uniform(230, 300)), speed=float(rng.uniform(20, 26)),
                    target_speed=float(rng.uniform(22, 28)), destination="exit" if take_exit else "3")
    _install_ego(env, ego, replace=env.vehicle, clear_radius=12.0)

    def finished() -> bool:
        _from, _to, _ = ego.lane_index
        s = ego.lane.local_coordinates(ego.position)[0]
        return (_to == "exit" and s > 120.0) or (_to == "3" and s > 150.0)

    return Episode("exit", seed, env, ego, duration_s=30.0, finished=finished,
                   info={"lanes": lanes, "take_exit": take_exit, **_traffic_info(traffic, density)})


def _traffic_info(traffic: Traffic, density) -> dict:
    if traffic.profile == "v1":
        return {}
    return {"profile": traffic.profile, "drivers": traffic.drivers, "traffic": density}


_BUILDERS = {"highway": _highway, "merge": _merge, "intersection": _intersection, "roundabout": _roundabout,
             "racetrack": _racetrack, "u_turn": _u_turn, "exit": _exit}


def make_episode(family: str, seed: int, profile: str = "v1") -> Episode:
    if family not in _BUILDERS:
        raise ValueError(f"unknown scenario family {family!r}, expected one of {ALL_FAMILIES}")
    if profile not in PROFILES:
        raise ValueError(f"unknown traffic profile {profile!r}, expected one of {PROFILES}")
    if profile == "v1" and family not in FAMILIES:
        raise ValueError(f"family {family!r} needs the v2 traffic profile (v1 has {FAMILIES})")
    for k, v in _IDM_DEFAULTS.items():
        setattr(IDMVehicle, k, v)
    # Our own draws come from a generator keyed by (seed, family); highway-env's come from
    # env.reset(seed=seed). Both are fixed by the seed. The v2 traffic draw has its own stream,
    # so that v1 episodes draw exactly what they always did.
    fam = ALL_FAMILIES.index(family)
    rng = np.random.default_rng([seed, fam])
    return _BUILDERS[family](seed, rng, _draw_traffic(profile, np.random.default_rng([seed, fam, 1])))
