"""Per-step rewards of paper §3.2 ("Reward signal"), from a scene's ground-truth geometry.

For a trajectory of T future poses (x, y, yaw) in the ego frame at t = 0 (steps t = 1 … T,
dt apart), with the ego at the origin at t = 0:

    r_ctr(t)  = [1 − d_ctr(t)/σ_ctr]_+                      (Eq. "bounded, scaled geometry rewards")
    r_clr(t)  = [d_clr(t)/σ_clr]_+, saturated at 1           (same equation; see below)
    r_comf(t) = −(λ_Δa·|Δa_t| + λ_α·|α_t|)·1{|v_t| > ε_spd}  (comfort equation)
    r_prog(t) = min(v_t / max(v_ref(t), ε_spd), 1)            (progress against the expert)
    r_col(t)  = −1{d_clr(t) = 0}                             (a collision at step t)
    r_t       = w_ctr·r_ctr(t) + w_clr·r_clr(t) + w_comf·r_comf(t) + w_prog·r_prog(t) + w_col·r_col(t)
                                                             (per-step reward used by SAC)

The paper's reward is the first three terms (w_prog = w_col = 0, the defaults). PDMS also rewards
progress (EP, against the expert's) and zeroes an episode with a collision (NC); r_prog and r_col
are those two: v_ref(t) is the logged (expert's) speed at step t, so that matching the expert's
pace earns the full term and stopping earns none, and r_col is −1 at every step where the ego box
overlaps another agent's.

d_ctr(t): distance (m) of pose t to the nearest lane centre line of the scene (`SceneSample.lanes`).
d_clr(t): distance (m) between the ego box at pose t and the nearest other agent's oriented box
at the same step (`SceneSample.agents[H + t − 1]`, valid rows only); 0 when they overlap; +∞ with
no agent. The paper calls both rewards "bounded", so r_clr is clipped at 1 (`clr_saturate`):
beyond σ_clr of clearance the reward no longer grows, and an absent agent gives 1.
Kinematics (v_t, a_t, ω_t, α_t) come from finite differences of (x_t, y_t, yaw_t) as in §3.1a:
v_t = ‖p_t − p_{t−1}‖/dt (p_0 = origin), a_t = (v_t − v_{t−1})/dt with v_0 the current speed,
Δa_t = a_t − a_{t−1} (a_0 = the current acceleration), ω_t = wrap(yaw_t − yaw_{t−1})/dt and
α_t = (ω_t − ω_{t−1})/dt (ω_0 = the last history yaw rate).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RewardConfig:
    sigma_ctr: float = 2.0  # σ_ctr (m): r_ctr reaches 0 at this distance from the centre line
    sigma_clr: float = 5.0  # σ_clr (m): the clearance at which r_clr saturates
    clr_saturate: bool = True
    lambda_da: float = 0.1  # λ_Δa (per m/s²)
    lambda_alpha: float = 0.5  # λ_α (per rad/s²)
    eps_speed: float = 0.5  # ε_spd (m/s), the low-speed mask
    w_ctr: float = 1.0
    w_clr: float = 1.0
    w_comf: float = 1.0
    w_prog: float = 0.0  # progress against the expert's speed (0: the paper's reward)
    w_col: float = 0.0  # the collision penalty (0: the paper's reward)


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def distance_to_polylines(points: np.ndarray, lines: list[np.ndarray]) -> np.ndarray:
    """[N] distance of each point [N,2] to the nearest segment of any polyline; +∞ without lines."""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    best = np.full(len(pts), np.inf)
    for line in lines:
        q = np.asarray(line, np.float64)
        if len(q) == 1:
            best = np.minimum(best, np.hypot(*(pts - q[0]).T))
            continue
        a, v = q[:-1], q[1:] - q[:-1]  # [S,2]
        ll = np.maximum((v * v).sum(1), 1e-12)
        d = pts[:, None, :] - a[None]  # [N,S,2]
        t = np.clip((d * v[None]).sum(-1) / ll, 0.0, 1.0)
        foot = a[None] + t[..., None] * v[None]
        best = np.minimum(best, np.hypot(*(pts[:, None, :] - foot).transpose(2, 0, 1)).min(1))
    return best


def box_corners(x, y, yaw, length, width) -> np.ndarray:
    """[..., 4, 2] corners of oriented boxes (centre, heading, full length and width)."""
    x, y, yaw, length, width = np.broadcast_arrays(*(np.asarray(v, np.float64) for v in (x, y, yaw, length, width)))
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2, width / 2
    lx = np.stack([hl, hl, -hl, -hl], -1)
    ly = np.stack([hw, -hw, -hw, hw], -1)
    cx = x[..., None] + c[..., None] * lx - s[..., None] * ly
    cy = y[..., None] + s[..., None] * lx + c[..., None] * ly
    return np.stack([cx, cy], -1)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test for convex quadrilaterals a, b [..., 4, 2] (broadcast): [...] bool."""
    a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
    sep = np.zeros(a.shape[:-2], bool)
    for poly in (a, b):
        for i in range(4):
            e = poly[..., (i + 1) % 4, :] - poly[..., i, :]
            n = np.stack([-e[..., 1], e[..., 0]], -1)[..., None, :]  # axis normal to the edge
            pa, pb = (a * n).sum(-1), (b * n).sum(-1)
            sep |= (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~sep


def _point_segment(p: np.ndarray, s0: np.ndarray, s1: np.ndarray) -> np.ndarray:
    v = s1 - s0
    ll = np.maximum((v * v).sum(-1), 1e-12)
    t = np.clip(((p - s0) * v).sum(-1) / ll, 0.0, 1.0)
    return np.linalg.norm(p - (s0 + t[..., None] * v), axis=-1)


def box_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distance between oriented boxes a, b [..., 4, 2] (broadcast); 0 when they overlap."""
    a, b = np.broadcast_arrays(np.asarray(a, np.float64), np.asarray(b, np.float64))
    d = np.full(a.shape[:-2], np.inf)
    for p, q in ((a, b), (b, a)):
        # Every corner of p [..., 4, 1, 2] against every edge of q [..., 1, 4, 2] at once.
        d = np.minimum(d, _point_segment(p[..., :, None, :], q[..., None, :, :],
                                         np.roll(q, -1, axis=-2)[..., None, :, :]).min((-2, -1)))
    return np.where(boxes_overlap(a, b), 0.0, d)


def kinematics(traj: np.ndarray, dt: float, v0: float = 0.0, a0: float = 0.0, w0: float = 0.0) -> dict:
    """Finite-difference kinematics of T poses [..., T, ≥3] after the origin: v, a, Δa, ω, α, each
    [..., T] (any leading dimensions: one trajectory or many)."""
    traj = np.asarray(traj, np.float64)[..., :3]
    p = np.concatenate([np.zeros(traj.shape[:-2] + (1, 3)), traj], -2)
    d = np.diff(p, axis=-2)
    v = np.hypot(d[..., 0], d[..., 1]) / dt
    lead = traj.shape[:-2] + (1,)
    acc = np.diff(np.concatenate([np.full(lead, v0), v], -1), axis=-1) / dt
    da = np.diff(np.concatenate([np.full(lead, a0), acc], -1), axis=-1)
    w = wrap(d[..., 2]) / dt
    alpha = np.diff(np.concatenate([np.full(lead, w0), w], -1), axis=-1) / dt
    return {"v": v, "a": acc, "da": da, "omega": w, "alpha": alpha}


def lane_distance(traj: np.ndarray, sample) -> np.ndarray:
    """d_ctr(t) [..., T]: distance of each pose [..., T, ≥2] to the nearest lane centre line."""
    traj = np.asarray(traj)
    d = distance_to_polylines(traj[..., :2].reshape(-1, 2), [ln.centre for ln in sample.lanes])
    return d.reshape(traj.shape[:-1])


def clearance(traj: np.ndarray, sample, saturate_at: float | None = None) -> np.ndarray:
    """d_clr(t) [..., T]: ego-box distance at each pose [..., T, ≥3] to the nearest valid agent box
    at the same step (+∞ if none); `saturate_at` as in `clearance_at`."""
    traj = np.asarray(traj, np.float64)
    T = traj.shape[-2]
    steps = np.broadcast_to(np.arange(T), traj.shape[:-1])
    return clearance_at(traj.reshape(-1, traj.shape[-1]), steps.reshape(-1), sample,
                        saturate_at).reshape(traj.shape[:-1])


def clearance_at(poses: np.ndarray, steps: np.ndarray, sample, saturate_at: float | None = None) -> np.ndarray:
    """[P] ego-box distance of poses [P, ≥3], pose p at future step steps[p] + 1, to the nearest
    valid agent box at that step (+∞ if none). With `saturate_at`, a pair whose centres lie so far
    apart that the boxes cannot come within that distance is not measured: its distance is only
    known to be at least `saturate_at` and is reported as the larger of that and the centres'
    lower bound (what a reward that saturates there needs, at a fraction of the cost)."""
    poses = np.asarray(poses, np.float64)
    steps = np.asarray(steps, np.int64)
    H = len(sample.history)
    if sample.agents.shape[1] == 0:
        return np.full(len(poses), np.inf)
    ag = np.nan_to_num(sample.agents[H + steps].astype(np.float64))  # [P,N,6]
    valid = sample.agent_valid[H + steps]  # [P,N]
    centre = np.hypot(poses[:, None, 0] - ag[..., 0], poses[:, None, 1] - ag[..., 1])  # [P,N]
    reach = 0.5 * (np.hypot(sample.ego_length, sample.ego_width) + np.hypot(ag[..., 3], ag[..., 4]))
    bound = centre - reach  # box distance ≥ centre distance − both half-diagonals
    floor = 0.0 if saturate_at is None else saturate_at
    near = valid & (bound < saturate_at) if saturate_at is not None else valid
    d = np.where(valid, np.maximum(bound, floor), np.inf)
    p, n = np.nonzero(near)
    if len(p):
        ego = box_corners(poses[p, 0], poses[p, 1], poses[p, 2], sample.ego_length, sample.ego_width)
        a = ag[p, n]
        d[p, n] = box_distance(ego, box_corners(a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4]))
    return d.min(-1)


def history_rates(sample) -> tuple[float, float, float]:
    h = np.asarray(sample.history, np.float64)
    v0, a0 = float(h[-1, 3]), float(h[-1, 4]) if h.shape[1] > 4 else 0.0
    w0 = float(wrap(h[-1, 2] - h[-2, 2]) / sample.dt_s) if len(h) > 1 else 0.0
    return v0, a0, w0


def step_rewards(traj: np.ndarray, sample, cfg: RewardConfig = RewardConfig()) -> dict:
    """The per-step reward r_t [..., T] of trajectories [..., T, ≥3] in `sample`'s scene (one
    trajectory [T, ≥3] or many), with its parts."""
    traj = np.asarray(traj, np.float64)
    v0, a0, w0 = history_rates(sample)
    v_ref = np.broadcast_to(reference_speed(sample), traj.shape[:-1])
    return combine(lane_distance(traj, sample), clearance(traj, sample, cfg.sigma_clr if cfg.clr_saturate else None),
                   kinematics(traj, sample.dt_s, v0, a0, w0), cfg, v_ref)


def reference_speed(sample) -> np.ndarray:
    """v_ref(t) [T]: the logged (expert's) speed at each future step."""
    return np.asarray(sample.future, np.float64)[:, 3]


def combine(d_ctr: np.ndarray, d_clr: np.ndarray, k: dict, cfg: RewardConfig, v_ref: np.ndarray | None = None) -> dict:
    """r_t and its parts from the distances and the kinematics ("v", "da", "alpha"), elementwise;
    `v_ref` (the same shape) is needed when the progress term is on."""
    r_ctr = np.maximum(1.0 - d_ctr / cfg.sigma_ctr, 0.0)
    r_clr = np.maximum(d_clr / cfg.sigma_clr, 0.0)
    r_clr = np.minimum(r_clr, 1.0) if cfg.clr_saturate else np.where(np.isfinite(r_clr), r_clr, 1.0)
    moving = np.abs(k["v"]) > cfg.eps_speed  # 1{|v_t| > ε_spd}
    r_comf = -(cfg.lambda_da * np.abs(k["da"]) + cfg.lambda_alpha * np.abs(k["alpha"])) * moving
    r = cfg.w_ctr * r_ctr + cfg.w_clr * r_clr + cfg.w_comf * r_comf
    r_col = -(np.asarray(d_clr) <= 0.0).astype(np.float64)
    r_prog = np.zeros_like(r, dtype=np.float64)
    if cfg.w_prog:
        if v_ref is None:
            raise ValueError("the progress reward needs the reference speeds v_ref")
        r_prog = np.minimum(np.asarray(k["v"]) / np.maximum(v_ref, cfg.eps_speed), 1.0)
    r = r + cfg.w_prog * r_prog + cfg.w_col * r_col
    return {"reward": r, "r_ctr": r_ctr, "r_clr": r_clr, "r_comf": r_comf, "r_prog": r_prog, "r_col": r_col,
            "d_ctr": d_ctr, "d_clr": d_clr, "moving": moving}


def batch_rewards(trajs, samples, cfg: RewardConfig = RewardConfig()) -> np.ndarray:
    """[B,T] per-step rewards of trajectories [B,T,≥3] (numpy or torch), one scene each."""
    arr = trajs.detach().cpu().numpy() if hasattr(trajs, "detach") else np.asarray(trajs)
    return np.stack([step_rewards(t, s, cfg)["reward"] for t, s in zip(arr, samples)]).astype(np.float32)
