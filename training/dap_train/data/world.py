"""highway-env → the project's world frame: lane geometry and road-user snapshots.

highway-env draws its world with the y axis pointing down the screen, so read as a right-handed
plane its traffic drives on the left and its "right turns" turn counter-clockwise. Every
coordinate taken from it is mirrored here (y → −y, heading → −heading): the data's world is then
right-handed (x, y, yaw counter-clockwise), traffic keeps right and a right turn is a right turn,
exactly as the simulator's own rendering shows it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import LineType, StraightLane
from highway_env.vehicle.objects import Obstacle

# Curved lanes are sampled this finely (m): the chord error on the 9 m turn radius of the
# intersection is then under 3 cm.
CURVE_STEP_M = 1.5

LINE_NAMES = {LineType.NONE: "none", LineType.STRIPED: "striped", LineType.CONTINUOUS: "continuous",
              LineType.CONTINUOUS_LINE: "continuous"}


def mirror_xy(p: np.ndarray) -> np.ndarray:
    p = np.array(p, np.float64)
    p[..., 1] = -p[..., 1]
    return p


def wrap(a):
    """Angles to (−π, π]."""
    return np.pi - np.mod(np.pi - np.asarray(a, np.float64), 2.0 * np.pi)


@dataclass
class LaneGeom:
    """One highway-env lane in the data's world frame. `left`/`right` are the lane's side lines
    at the same stations as `centre` (the lane polygon is left + reversed right)."""

    id: str
    width: float
    left_type: str
    right_type: str
    centre: np.ndarray  # [n,2]
    left: np.ndarray  # [n,2]
    right: np.ndarray  # [n,2]


def lane_index_id(index) -> str:
    return f"{index[0]}>{index[1]}>{index[2]}"


def extract_lanes(network) -> list[LaneGeom]:
    out = []
    for _from, tos in network.graph.items():
        for _to, lanes in tos.items():
            for i, lane in enumerate(lanes):
                length = float(lane.length)
                if type(lane) is StraightLane:  # exact with its two ends (SineLane subclasses it)
                    s = np.array([0.0, length])
                else:
                    s = np.linspace(0.0, length, max(2, int(np.ceil(length / CURVE_STEP_M)) + 1))
                w = float(lane.width_at(0.0))
                # highway-env's lateral +w/2 is its side 1, the right-hand line once mirrored.
                pts = lambda lat: mirror_xy(np.array([lane.position(si, lat) for si in s]))
                lt = lane.line_types or [LineType.STRIPED, LineType.STRIPED]
                out.append(LaneGeom(id=lane_index_id((_from, _to, i)), width=w,
                                    left_type=LINE_NAMES.get(lt[0], "none"), right_type=LINE_NAMES.get(lt[1], "none"),
                                    centre=pts(0.0), left=pts(-w / 2), right=pts(w / 2)))
    return out


def painted_lines(lanes: list[LaneGeom]) -> list[np.ndarray]:
    """Side lines that are painted (highway-env marks each shared line on one lane only)."""
    out = []
    for ln in lanes:
        if ln.left_type != "none":
            out.append(ln.left)
        if ln.right_type != "none":
            out.append(ln.right)
    return out


# Road users: id, kind (0 vehicle, 1 static obstacle), x, y, yaw, length, width, speed.
KIND_VEHICLE, KIND_OBSTACLE = 0, 1
KIND_NAMES = ("vehicle", "obstacle")


def pose_of(v) -> tuple[float, float, float]:
    return float(v.position[0]), -float(v.position[1]), float(wrap(-v.heading))


def snapshot(road, ego, counter: list[int]) -> np.ndarray:
    """[N,8] rows (id, kind, x, y, yaw, length, width, speed) of every road user but the ego.
    Ids are tagged onto the objects themselves (Python's id() is reused once an object is
    freed, and vehicles leave the intersection and roundabout); `counter` holds the next id."""
    rows = []
    for v in list(road.vehicles) + list(road.objects):
        if v is ego:
            continue
        k = getattr(v, "_dap_id", None)
        if k is None:
            k = v._dap_id = counter[0]
            counter[0] += 1
        x, y, yaw = pose_of(v)
        kind = KIND_OBSTACLE if isinstance(v, Obstacle) else KIND_VEHICLE
        rows.append((k, kind, x, y, yaw, float(v.LENGTH), float(v.WIDTH), max(float(v.speed), 0.0)))
    return np.array(rows, np.float64).reshape(-1, 8)
