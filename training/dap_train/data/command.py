"""The driving command from the planned route, the way NAVSIM and AlpaSim derive it: take the
route's centre line a look-ahead distance ahead and compare its lateral displacement with a
threshold (AlpaSim: `determine_command_from_route`, lateral offset > threshold → LEFT,
< −threshold → RIGHT, else STRAIGHT).

Choices of ours, each so that only a turn of the route reads as a turn:
- the displacement is measured in the route's own frame at the ego's projection onto it, so that
  the ego's offset inside its lane or a lane change does not count;
- the look-ahead grows with speed and the threshold with the look-ahead, so that a gentle bend
  at highway speed is not a turn while a junction 30 m ahead is;
- the route's heading must also have turned the same way by MIN_TURN_RAD: where a road has fewer
  lanes than the one before (the merge lane ends), the route steps sideways without turning.
"""
from __future__ import annotations

import numpy as np

from dap_train.data.world import wrap

UNSPECIFIED, LEFT, STRAIGHT, RIGHT = 0, 1, 2, 3
MIN_LOOKAHEAD_M = 30.0
LOOKAHEAD_S = 4.0  # the planning horizon
THRESHOLD_RATIO = 0.1  # lateral threshold = 0.1 × look-ahead (≥ 3 m)
MIN_TURN_RAD = np.radians(10.0)


def lookahead_m(speed: float) -> float:
    return max(MIN_LOOKAHEAD_M, LOOKAHEAD_S * max(speed, 0.0))


def command_from_route_shape(lateral_m: float, turn_rad: float, lookahead: float) -> int:
    """lateral_m: left-positive offset of the look-ahead point; turn_rad: the route's heading
    change up to it (counter-clockwise positive)."""
    thr = THRESHOLD_RATIO * lookahead
    if lateral_m > thr and turn_rad > MIN_TURN_RAD:
        return LEFT
    if lateral_m < -thr and turn_rad < -MIN_TURN_RAD:
        return RIGHT
    return STRAIGHT


def _along_route(net, route, lane_id: int, s: float):
    """Position and heading at arc length s along the route from the start of its first road.
    A road without a lane id keeps the previous lane id, clamped to the road's lane count
    (highway-env's own position_heading_along_route clamps against the wrong road)."""
    for k, (_from, _to, i) in enumerate(route):
        n = len(net.graph[_from][_to])
        lane_id = min(i if i is not None else lane_id, n - 1)
        lane = net.get_lane((_from, _to, lane_id))
        if s <= lane.length or k == len(route) - 1:
            return lane.position(s, 0.0), lane.heading_at(s)
        s -= lane.length
    raise ValueError("empty route")


def route_command(ego) -> tuple[int, float, float]:
    """(command, lateral displacement in m, heading change in rad) of a highway-env vehicle with a planned route, in
    the data's mirrored world frame (left is +y there; see world.py)."""
    net = ego.road.network
    route = list(ego.route or [ego.lane_index])
    _from, _to, i = route[0]
    lane_id = ego.lane_index[2] if ego.lane_index[:2] == (_from, _to) else (i or 0)
    lane_id = min(lane_id, len(net.graph[_from][_to]) - 1)
    s0, _ = net.get_lane((_from, _to, lane_id)).local_coordinates(ego.position)
    d = lookahead_m(ego.speed)
    p0, h0 = _along_route(net, route, lane_id, s0)
    p1, h1 = _along_route(net, route, lane_id, s0 + d)
    dx, dy = p1[0] - p0[0], p1[1] - p0[1]
    # Left-positive offset and counter-clockwise turn in highway-env's frame, then mirrored
    # (its +y is our −y, its counter-clockwise our clockwise).
    lateral = -float(-np.sin(h0) * dx + np.cos(h0) * dy)
    turn = -float(wrap(h1 - h0))
    return command_from_route_shape(lateral, turn, d), lateral, turn
