"""One logged scene: what a planner request holds, plus the ground truth that the metrics and
rewards need. Everything is in the ego frame at t = 0 (x forward, y left, yaw counter-clockwise,
wrapped to (−π, π]) except the rasters, each of which is in its own frame's ego frame."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dap_train.config import RasterSpec

# Columns of SceneSample.history / .future.
EGO_COLUMNS = ("x", "y", "yaw", "speed", "acceleration")
# Columns of SceneSample.agents.
AGENT_COLUMNS = ("x", "y", "yaw", "length", "width", "speed")


@dataclass
class Lane:
    """A lane piece inside the crop disc. Several pieces can share a lane id when the lane
    leaves the disc and comes back (a roundabout ring)."""

    id: str
    width: float
    left_type: str  # "none" | "striped" | "continuous"
    right_type: str
    centre: np.ndarray  # [n,2] float32
    left: np.ndarray  # [n,2] float32, the left side line at the same stations
    right: np.ndarray  # [n,2] float32

    def polygon(self) -> np.ndarray:
        """The lane's drivable polygon, [2n,2]."""
        return np.concatenate([self.left, self.right[::-1]])


@dataclass
class SceneSample:
    scene_id: str
    family: str
    split: str
    seed: int
    command: int  # DrivingCommand: 0 unspecified, 1 left, 2 straight, 3 right
    t0_s: float  # simulation time of t = 0
    dt_s: float
    history: np.ndarray  # [H,5] EGO_COLUMNS at t = −(H−1)·dt … 0 (the last is the origin)
    future: np.ndarray  # [T,5] EGO_COLUMNS at t = dt … T·dt
    bev: np.ndarray  # [H,C,h,w] uint8 0/255, frame k in the ego frame of history pose k
    bev_future: np.ndarray  # [T,C,h,w] uint8, frame k in the ego frame of future pose k
    agent_ids: np.ndarray  # [N] int32, stable within the episode
    agent_kinds: list[str]  # [N] "vehicle" | "obstacle"
    agents: np.ndarray  # [H+T,N,6] float32 AGENT_COLUMNS, NaN where absent
    agent_valid: np.ndarray  # [H+T,N] bool
    lanes: list[Lane]
    ego_length: float
    ego_width: float
    raster: RasterSpec
    source: dict = field(default_factory=dict)  # simulator, frequencies, scenario parameters

    @property
    def history_times(self) -> np.ndarray:
        h = len(self.history)
        return (np.arange(h) - (h - 1)) * self.dt_s

    @property
    def future_times(self) -> np.ndarray:
        return (np.arange(len(self.future)) + 1) * self.dt_s

    @property
    def agent_times(self) -> np.ndarray:
        return np.concatenate([self.history_times, self.future_times])

    def to_scene(self):
        """The request part, as the reference decoder and training take it (decode.Scene)."""
        from dap_train.model.decode import Scene  # torch is imported only where it is used

        return Scene(command=int(self.command), poses=self.history[:, :3].astype(np.float64),
                     speeds=self.history[:, 3].astype(np.float64), bev=self.bev)

    def future_xyyv(self) -> np.ndarray:
        """[T,4] x, y, yaw, speed: the `futures` rows of train.bc.SequenceBatch."""
        return self.future[:, :4].astype(np.float64)
