"""Builders of the request's messages from plain sequences or numpy arrays (numpy is not needed):
structured observations (`SceneObservation`, `Agent`, `Lane`), ego states and BEV rasters.

Coordinates are in the frame of the request's ego poses (x forward, y left, metres; yaw
counter-clockwise, radians), as the proto says. Every shape or value error is a ValueError that
names the argument and the index."""
from __future__ import annotations

import math
from typing import Sequence

from .pb import planner_pb2 as pb

AGENT_CLASSES = {"unspecified": pb.AGENT_CLASS_UNSPECIFIED, "vehicle": pb.AGENT_CLASS_VEHICLE,
                 "obstacle": pb.AGENT_CLASS_OBSTACLE}
BOUNDARIES = {"unknown": pb.LANE_BOUNDARY_UNKNOWN, "none": pb.LANE_BOUNDARY_NONE,
              "striped": pb.LANE_BOUNDARY_STRIPED, "continuous": pb.LANE_BOUNDARY_CONTINUOUS}


def _plain(x):
    """numpy arrays (and scalars) as Python lists (and numbers); anything else as it is."""
    return x.tolist() if hasattr(x, "tolist") else x


def _number(v, where: str) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: expected a number, got {v!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"{where}: expected a finite number, got {f}")
    return f


def rows(x, width: int, name: str) -> list[list[float]]:
    """`x` as N rows of `width` finite numbers ([N, width]; N may be 0)."""
    x = _plain(x)
    if isinstance(x, (str, bytes)) or not isinstance(x, Sequence):
        raise ValueError(f"{name}: expected a sequence of rows of {width} numbers, got {type(x).__name__}")
    out = []
    for i, r in enumerate(x):
        r = _plain(r)
        if isinstance(r, (str, bytes)) or not isinstance(r, Sequence) or len(r) != width:
            raise ValueError(f"{name}[{i}]: expected {width} numbers, got {r!r}")
        out.append([_number(v, f"{name}[{i}][{j}]") for j, v in enumerate(r)])
    return out


def _per_item(x, n: int, name: str, default) -> list:
    """One value per item: a sequence of n, or one value for all (None: `default`)."""
    x = _plain(x)
    if x is None:
        return [default] * n
    if isinstance(x, (str, bytes)) or not isinstance(x, Sequence):
        return [x] * n
    if len(x) != n:
        raise ValueError(f"{name}: expected {n} values (one per item), got {len(x)}")
    return list(x)


def _enum(v, table: dict, name: str) -> int:
    if isinstance(v, str):
        if v.lower() not in table:
            raise ValueError(f"{name}: {v!r} is not one of {', '.join(table)}")
        return table[v.lower()]
    if isinstance(v, bool) or not isinstance(v, int) or v not in table.values():
        raise ValueError(f"{name}: expected one of {', '.join(table)} (or its enum value), got {v!r}")
    return v


def agents(boxes, speeds=None, classes=None) -> list:
    """Agents from boxes [N, 5] (x, y, yaw, length, width), speeds [N] (m/s; None: 0) and classes
    (one per agent or one for all: "vehicle", "obstacle", "unspecified" or the AgentClass value;
    None: vehicle)."""
    b = rows(boxes, 5, "boxes")
    v = [_number(s, f"speeds[{i}]") for i, s in enumerate(_per_item(speeds, len(b), "speeds", 0.0))]
    c = [_enum(k, AGENT_CLASSES, f"classes[{i}]") for i, k in enumerate(_per_item(classes, len(b), "classes", "vehicle"))]
    for i, (r, s) in enumerate(zip(b, v)):
        if r[3] <= 0 or r[4] <= 0:
            raise ValueError(f"boxes[{i}]: length and width must be > 0, got {r[3]}, {r[4]}")
        if s < 0:
            raise ValueError(f"speeds[{i}]: must be >= 0, got {s}")
    return [pb.Agent(x=r[0], y=r[1], yaw=r[2], length=r[3], width=r[4], speed=s, **{"class": k})
            for r, s, k in zip(b, v, c)]


def points(xy, name: str = "points") -> list:
    """Point2 messages from [P, 2] (x, y)."""
    return [pb.Point2(x=x, y=y) for x, y in rows(xy, 2, name)]


def lane(centerline, width: float, left="unknown", right="unknown", left_line=None, right_line=None,
         name: str = "lane"):
    """One Lane: its centre line [P >= 2, 2] in driving order, its width (m), the kinds of its
    left and right boundaries ("unknown", "none", "striped", "continuous" or the LaneBoundary
    value), and the painted side lines [Q, 2] where the map has them."""
    c = points(centerline, f"{name}.centerline")
    if len(c) < 2:
        raise ValueError(f"{name}.centerline: expected at least 2 points, got {len(c)}")
    w = _number(width, f"{name}.width")
    if w <= 0:
        raise ValueError(f"{name}.width: must be > 0, got {w}")
    return pb.Lane(centerline=c, width_m=w, left_boundary=_enum(left, BOUNDARIES, f"{name}.left"),
                   right_boundary=_enum(right, BOUNDARIES, f"{name}.right"),
                   left_line=points(left_line, f"{name}.left_line") if left_line is not None else [],
                   right_line=points(right_line, f"{name}.right_line") if right_line is not None else [])


def lanes(centerlines, widths, left="unknown", right="unknown") -> list:
    """Lanes from centre lines (each [P, 2]), widths (one per lane or one for all) and boundary
    kinds (one per lane or one for all)."""
    cl = list(_plain(centerlines))
    n = len(cl)
    ws, ls, rs = (_per_item(x, n, nm, None) for x, nm in ((widths, "widths"), (left, "left"), (right, "right")))
    return [lane(c, w, lk, rk, name=f"lanes[{i}]") for i, (c, w, lk, rk) in enumerate(zip(cl, ws, ls, rs))]


def scene(boxes=None, speeds=None, classes=None, lanes=()) -> object:
    """A SceneObservation: the agents of `boxes`/`speeds`/`classes` (see `agents`) and `lanes`
    (Lane messages, e.g. from `lanes()` or `lane()`)."""
    a = agents(boxes, speeds, classes) if boxes is not None else []
    return pb.SceneObservation(agents=a, lanes=list(lanes))


def ego_state(x: float, y: float, yaw: float, t: float, speed: float = 0.0, acceleration: float = 0.0):
    """An EgoState (speed clipped at 0, as the server requires speed >= 0)."""
    return pb.EgoState(pose=pb.Pose2D(x=float(x), y=float(y), yaw=float(yaw)), t=float(t),
                       speed=max(float(speed), 0.0), acceleration=float(acceleration))


def bev_raster(raster):
    """A BevRaster from a uint8 array [C, H, W] (numpy), or (channels, height, width, bytes)."""
    if isinstance(raster, tuple) and len(raster) == 4:
        c, h, w, data = raster
        return pb.BevRaster(channels=int(c), height=int(h), width=int(w), data=bytes(data))
    shape = getattr(raster, "shape", None)
    if shape is None or len(shape) != 3:
        raise ValueError(f"raster: expected a [C, H, W] uint8 array or (C, H, W, bytes), got {type(raster).__name__}")
    if str(getattr(raster, "dtype", "")) != "uint8":
        raise ValueError(f"raster: expected dtype uint8, got {raster.dtype}")
    c, h, w = (int(s) for s in shape)
    data = raster.tobytes(order="C")
    return pb.BevRaster(channels=c, height=h, width=w, data=data)
