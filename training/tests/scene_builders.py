"""Hand-built SceneSamples for the reward and metric tests: straight lanes along x, boxes."""
import numpy as np

from dap_train.config import RasterSpec
from dap_train.data.sample import Lane, SceneSample


def straight_lane(y: float, width: float = 4.0, x0: float = -50.0, x1: float = 150.0, lid: str = "a") -> Lane:
    c = np.array([[x0, y], [x1, y]], np.float32)
    return Lane(lid, width, "continuous", "continuous", c, c + [0, width / 2], c - [0, width / 2])


def straight_future(speed: float, T: int = 4, dt: float = 0.5, y: float = 0.0) -> np.ndarray:
    t = (np.arange(T) + 1) * dt
    return np.stack([speed * t, np.full(T, y), np.zeros(T), np.full(T, speed), np.zeros(T)], 1).astype(np.float32)


def make_sample(future: np.ndarray, lanes=None, agents=None, H: int = 2, dt: float = 0.5, speed: float | None = None,
                seed: int = 0):
    """agents: [T,N,6] future boxes (x, y, yaw, length, width, speed) or None."""
    T = len(future)
    v = float(future[0, 3]) if speed is None else speed
    hist = np.stack([np.array([-(H - 1 - k) * dt * v, 0, 0, v, 0], np.float32) for k in range(H)])
    n = 0 if agents is None else agents.shape[1]
    boxes = np.full((H + T, n, 6), np.nan, np.float32)
    if n:
        boxes[H:] = agents
    return SceneSample(scene_id="hand", family="highway", split="test", seed=seed, command=2, t0_s=0.0, dt_s=dt,
                       history=hist, future=future.astype(np.float32),
                       bev=np.zeros((H, 5, 8, 4), np.uint8), bev_future=np.zeros((T, 5, 8, 4), np.uint8),
                       agent_ids=np.arange(n, dtype=np.int32), agent_kinds=["vehicle"] * n, agents=boxes,
                       agent_valid=~np.isnan(boxes[..., 0]), lanes=[straight_lane(0.0)] if lanes is None else lanes,
                       ego_length=5.0, ego_width=2.0, raster=RasterSpec())
