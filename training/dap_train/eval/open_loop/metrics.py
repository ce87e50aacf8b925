"""Open-loop metrics on logged scenes (the test split), for a planner or a baseline.

    python -m dap_train.eval.open_loop.metrics --data DIR [--model models/NAME] [--split test] [--limit N]

All positions are in the ego frame at t = 0; a trajectory is T poses (x, y, yaw) at
t = dt … T·dt (dt = 0.5 s, T = 8 by default). With e_t = ‖p̂_t − p_t‖₂ the displacement error
of step t against the logged future:

  l2_{h}s      e at the step at h seconds (h = 1, 2, 3, 4; UniAD's "L2 at h");
  l2_avg_{h}s  mean of e over the steps up to h seconds (ST-P3's L2 at h);
  l2_avg       mean of l2_avg_{1,2,3,4}s (the "Avg." column of the ST-P3/UniAD tables);
  ade, fde     mean of e over all T steps, e_T;
  collision_rate   fraction of scenes in which the ego box (ego_length × ego_width, centred on
               the predicted pose, oriented by its yaw) overlaps a valid agent box at the same step
               (separating-axis test of oriented rectangles) at any step; scenes whose logged
               future already collides are excluded (`collision_excluded` counts them);
               collision_rate_{h}s the same over the steps up to h seconds;
  offroad_rate fraction of scenes with a step whose predicted centre lies off the drivable area
               (the union of the scene's lanes: within half a lane width of a centre-line segment
               or interior vertex, data.geometry.point_on_lanes, the raster's drivable layer);
               scenes whose logged future is off-road are excluded likewise;
  bev_token_acc_copy_last  the same for the last history frame's codes copied to every future
                 step (the baseline a BEV forecast must beat)
  bev_token_acc  fraction of predicted future BEV tokens equal to the VQ-VAE codes of the logged
               future rasters (planners that predict BEV tokens only).

Aggregates are means over scenes (each scene weighs the same); every value is per metric over
the scenes it applies to, with the counts alongside. `constant_velocity` is the baseline: the
current speed held along the current heading.
"""
from __future__ import annotations

import argparse
import math
import json
from pathlib import Path

import numpy as np

from dap_train.data.geometry import point_on_lanes
from dap_train.train.rewards import box_corners, boxes_overlap

HORIZONS_S = (1.0, 2.0, 3.0, 4.0)


def _tag(h: float) -> str:
    return f"{h:g}s"


def displacement_metrics(pred: np.ndarray, gt: np.ndarray, dt: float) -> dict:
    """pred, gt [B,T,≥2]: the L2/ADE/FDE means over the batch."""
    e = np.linalg.norm(np.asarray(pred, np.float64)[..., :2] - np.asarray(gt, np.float64)[..., :2], axis=-1)
    T = e.shape[1]
    out: dict = {}
    avgs = []
    for h in HORIZONS_S:
        k = int(round(h / dt))
        if k < 1 or k > T:
            continue
        out[f"l2_{_tag(h)}"] = float(e[:, k - 1].mean())
        out[f"l2_avg_{_tag(h)}"] = float(e[:, :k].mean())
        avgs.append(out[f"l2_avg_{_tag(h)}"])
    if avgs:
        out["l2_avg"] = float(np.mean(avgs))
    out["ade"] = float(e.mean())
    out["fde"] = float(e[:, -1].mean())
    out["l2_per_step"] = e.mean(0).tolist()
    return out


def collision_steps(traj: np.ndarray, sample) -> np.ndarray:
    """bool[T]: the ego box at pose t overlaps a valid agent box at future step t."""
    traj = np.asarray(traj, np.float64)
    H, T = len(sample.history), len(traj)
    if sample.agents.shape[1] == 0:
        return np.zeros(T, bool)
    ego = box_corners(traj[:, 0], traj[:, 1], traj[:, 2], sample.ego_length, sample.ego_width)
    ag = np.nan_to_num(sample.agents[H:H + T].astype(np.float64))
    boxes = box_corners(ag[..., 0], ag[..., 1], ag[..., 2], ag[..., 3], ag[..., 4])
    return (boxes_overlap(ego[:, None], boxes) & sample.agent_valid[H:H + T]).any(1)


def offroad_steps(traj: np.ndarray, sample) -> np.ndarray:
    """bool[T]: the predicted centre at step t is off every lane of the scene."""
    centres = [ln.centre for ln in sample.lanes]
    widths = [ln.width for ln in sample.lanes]
    return np.array([not point_on_lanes(np.asarray(p[:2], np.float64), centres, widths) for p in traj])


def step_outcomes(trajs, samples) -> dict:
    """Per scene and step: `collision` and `offroad` [B,T] bool of the trajectories [B,T,≥3], and
    `collision_gt`, `offroad_gt` [B] bool, whether the logged future itself collides or leaves the
    road anywhere (such scenes are excluded from that rate)."""
    trajs = np.asarray(trajs, np.float64)
    gt = [s.future[:, :3].astype(np.float64) for s in samples]
    return {"collision": np.stack([collision_steps(t, s) for t, s in zip(trajs, samples)]),
            "collision_gt": np.array([collision_steps(g, s).any() for g, s in zip(gt, samples)]),
            "offroad": np.stack([offroad_steps(t, s) for t, s in zip(trajs, samples)]),
            "offroad_gt": np.array([offroad_steps(g, s).any() for g, s in zip(gt, samples)])}


def scene_outcomes(trajs, samples, steps: dict | None = None) -> dict:
    """Per-scene values [B] behind the aggregates, for paired comparisons of two planners on the same
    scenes: `l2_4s` (the error at the last step, m), `collision`, `offroad` (float 0/1, NaN where the
    scene is excluded from that rate), and `episode` (the scene's episode seed). `steps`: the
    step_outcomes of the same trajectories, when already computed."""
    trajs = np.asarray(trajs, np.float64)
    gt = np.stack([s.future[:, :3] for s in samples]).astype(np.float64)
    o = step_outcomes(trajs, samples) if steps is None else steps
    return {"l2_4s": np.linalg.norm(trajs[:, -1, :2] - gt[:, -1, :2], axis=-1),
            "collision": np.where(o["collision_gt"], np.nan, o["collision"].any(1).astype(np.float64)),
            "offroad": np.where(o["offroad_gt"], np.nan, o["offroad"].any(1).astype(np.float64)),
            "episode": np.array([int(getattr(s, "seed", i)) for i, s in enumerate(samples)])}


def paired_difference(a, b, groups, n_boot: int = 2000, seed: int = 0) -> dict:
    """b − a of the per-scene values a, b [B] (NaN where a scene does not count; the same scenes in
    both), with a 95% interval from a bootstrap that resamples whole groups (the episodes): scenes of
    one episode are consecutive frames of one drive and far from independent, so resampling scenes
    would understate the spread. For 0/1 values, `only_a`/`only_b` count the scenes where just one
    of the two is 1 (the discordant pairs)."""
    a, b, groups = np.asarray(a, np.float64), np.asarray(b, np.float64), np.asarray(groups)
    if a.shape != b.shape or a.shape != groups.shape:
        raise ValueError(f"paired_difference: shapes {a.shape}, {b.shape}, {groups.shape} differ")
    keep = ~(np.isnan(a) | np.isnan(b))
    if (np.isnan(a) != np.isnan(b)).any():
        raise ValueError("paired_difference: a and b exclude different scenes")
    a, b, groups = a[keep], b[keep], groups[keep]
    out = {"scenes": int(len(a)), "groups": int(len(np.unique(groups)))}
    if not len(a):
        return {**out, "a": None, "b": None, "diff": None, "ci95": None}
    _, gi = np.unique(groups, return_inverse=True)
    n_g = np.bincount(gi).astype(np.float64)
    d_g = np.bincount(gi, weights=b - a)
    draws = np.random.default_rng(seed).multinomial(len(n_g), np.full(len(n_g), 1 / len(n_g)), size=n_boot)
    boot = (draws @ d_g) / np.maximum(draws @ n_g, 1)
    out.update({"a": float(a.mean()), "b": float(b.mean()), "diff": float((b - a).mean()),
                "ci95": [float(np.quantile(boot, 0.025)), float(np.quantile(boot, 0.975))]})
    if np.isin(a, (0.0, 1.0)).all() and np.isin(b, (0.0, 1.0)).all():
        out["only_a"] = int(((a == 1) & (b == 0)).sum())
        out["only_b"] = int(((a == 0) & (b == 1)).sum())
    return out


def constant_velocity(sample) -> np.ndarray:
    """[T,3] the baseline: speed v_0 held along the heading at t = 0 (x forward)."""
    T = len(sample.future)
    v0 = float(sample.history[-1, 3])
    t = (np.arange(T) + 1) * sample.dt_s
    return np.stack([v0 * t, np.zeros(T), np.zeros(T)], 1)


def lane_constant_velocity(sample, max_heading_rad: float = math.pi / 3) -> np.ndarray:
    """[T,3] the lane baseline: speed v_0 held along the centre line of the lane the ego is on.

    That lane is the lane piece whose centre line passes nearest the ego (the origin) among those
    whose direction there is within `max_heading_rad` of the ego's heading; the ego is projected on
    it and moves v_0 · t of arc length along it, straight on along its last segment past its end (the
    scene's lane pieces say nothing of which lane follows). With no such lane, constant velocity."""
    T = len(sample.future)
    v0 = float(sample.history[-1, 3])
    reach = v0 * (np.arange(T) + 1) * sample.dt_s
    best = None
    for ln in sample.lanes:
        q = np.asarray(ln.centre, np.float64)
        if len(q) < 2:
            continue
        a, v = q[:-1], q[1:] - q[:-1]
        ll = (v * v).sum(1)
        ok = ll > 1e-12
        if not ok.any():
            continue
        t = np.clip((-a * v).sum(1) / np.maximum(ll, 1e-12), 0.0, 1.0)
        foot = a + t[:, None] * v
        dist = np.where(ok, np.hypot(*foot.T), np.inf)
        heading = np.arctan2(v[:, 1], v[:, 0])
        dist = np.where(np.abs(np.angle(np.exp(1j * heading))) <= max_heading_rad, dist, np.inf)
        i = int(np.argmin(dist))
        if np.isfinite(dist[i]) and (best is None or dist[i] < best[0]):
            best = (float(dist[i]), q, i, float(t[i]))
    if best is None:
        return constant_velocity(sample)
    _, q, i, t = best
    seg = np.hypot(*np.diff(q, axis=0).T)
    # Arc length of the projection, then the stations of the poses along the line.
    s_of_vertex = np.concatenate([[0.0], np.cumsum(seg)])
    s0 = s_of_vertex[i] + t * seg[i]
    out = np.zeros((T, 3))
    for k, d in enumerate(s0 + reach):
        j = int(np.clip(np.searchsorted(s_of_vertex, d, side="right") - 1, 0, len(seg) - 1))
        while seg[j] <= 1e-9 and j > 0:
            j -= 1
        u = (q[j + 1] - q[j]) / max(seg[j], 1e-9)
        out[k, :2] = q[j] + (d - s_of_vertex[j]) * u
        out[k, 2] = math.atan2(u[1], u[0])
    return out


def bev_token_accuracy(pred: np.ndarray, gt: np.ndarray) -> float:
    return float((np.asarray(pred) == np.asarray(gt)).mean())


def _rate(flags: np.ndarray, keep: np.ndarray) -> float | None:
    return float(flags[keep].mean()) if keep.any() else None


def evaluate(trajs, samples, bev_pred=None, bev_gt=None, steps: dict | None = None) -> dict:
    """trajs [B,T,≥3] predicted poses for `samples` (data.SceneSample); bev_pred/bev_gt [B,T,M];
    `steps`: their step_outcomes, when already computed."""
    trajs = np.asarray(trajs, np.float64)
    gt = np.stack([s.future[:, :3] for s in samples]).astype(np.float64)
    dt = samples[0].dt_s
    out = {"scenes": len(samples), **displacement_metrics(trajs, gt, dt)}
    T = trajs.shape[1]
    o = step_outcomes(trajs, samples) if steps is None else steps
    col, col_gt, off, off_gt = o["collision"], o["collision_gt"], o["offroad"], o["offroad_gt"]
    out["collision_rate"] = _rate(col.any(1), ~col_gt)
    for h in HORIZONS_S:
        k = int(round(h / dt))
        if 1 <= k <= T:
            out[f"collision_rate_{_tag(h)}"] = _rate(col[:, :k].any(1), ~col_gt)
    out["collision_excluded"] = int(col_gt.sum())
    out["offroad_rate"] = _rate(off.any(1), ~off_gt)
    out["offroad_excluded"] = int(off_gt.sum())
    if bev_pred is not None and bev_gt is not None:
        out["bev_token_acc"] = bev_token_accuracy(bev_pred, bev_gt)
    return out


def planner_predictions(cfg, vq, backend, samples, batch: int = 64):
    """Greedy decode (decode.decode) of `samples`: ([B,T,3] poses, [B,T,M] BEV tokens)."""
    from dap_train.model.action_tokens import ActionTokenizer
    from dap_train.model.decode import decode, encode_scene_codes
    from dap_train.model.layout import Layout

    lay, tok = Layout(cfg), ActionTokenizer(cfg.actions, cfg.dt_s)
    poses, bev = [], []
    for i in range(0, len(samples), batch):
        scenes = [s.to_scene() for s in samples[i:i + batch]]
        for s, d in zip(scenes, decode(backend, lay, tok, scenes, encode_scene_codes(vq, scenes))):
            det = tok.detokenize(d.action_tokens.tolist(), float(s.speeds[-1]))
            poses.append([[p["x"], p["y"], p["yaw"]] for p in det])
            bev.append(d.bev_tokens)
    return np.array(poses), np.stack(bev)


def future_codes(vq, samples) -> np.ndarray:
    """[B,T,M] VQ-VAE codes of the logged future rasters."""
    from dap_train.train.bc import _encode_frames

    return _encode_frames(vq, np.stack([s.bev_future for s in samples]))


def _with_families(trajs, samples, bev_pred=None, bev_gt=None, steps: dict | None = None) -> dict:
    """evaluate() over all scenes, plus `by_family`: the same per scenario family (the per-step
    outcomes computed once, `steps` when given, and sliced per family)."""
    steps = step_outcomes(trajs, samples) if steps is None else steps
    out = evaluate(trajs, samples, bev_pred, bev_gt, steps)
    fams = sorted({getattr(s, "family", "") for s in samples})
    if len(fams) > 1:
        out["by_family"] = {}
        for f in fams:
            idx = [i for i, s in enumerate(samples) if s.family == f]
            sub = [samples[i] for i in idx]
            out["by_family"][f] = evaluate(np.asarray(trajs)[idx], sub,
                                           None if bev_pred is None else np.asarray(bev_pred)[idx],
                                           None if bev_gt is None else np.asarray(bev_gt)[idx],
                                           {k: v[idx] for k, v in steps.items()})
    return out


def evaluate_planner(cfg, vq, backend, samples, outcomes: bool = False):
    """The metrics of the greedy decode; with `outcomes`, (metrics, scene_outcomes)."""
    poses, bev = planner_predictions(cfg, vq, backend, samples)
    steps = step_outcomes(poses, samples)
    gt = future_codes(vq, samples)
    m = _with_families(poses, samples, bev, gt, steps)
    # The baseline of BEV token accuracy: the last history frame's codes, copied to every step.
    from dap_train.train.bc import _encode_frames

    last = _encode_frames(vq, np.stack([s.bev[-1:] for s in samples]))  # [B,1,M]
    copy = np.repeat(last, gt.shape[1], 1)
    m["bev_token_acc_copy_last"] = bev_token_accuracy(copy, gt)
    for f, fm in m.get("by_family", {}).items():
        idx = [i for i, s in enumerate(samples) if s.family == f]
        fm["bev_token_acc_copy_last"] = bev_token_accuracy(copy[idx], gt[idx])
    return (m, scene_outcomes(poses, samples, steps)) if outcomes else m


BASELINES = {"constant_velocity": constant_velocity, "lane_constant_velocity": lane_constant_velocity}


def evaluate_baseline(samples, outcomes: bool = False, baseline: str = "constant_velocity"):
    """The metrics of a baseline of BASELINES (constant velocity by default); with `outcomes`,
    (metrics, scene_outcomes)."""
    poses = np.stack([BASELINES[baseline](s) for s in samples])
    steps = step_outcomes(poses, samples)
    m = _with_families(poses, samples, steps=steps)
    return (m, scene_outcomes(poses, samples, steps)) if outcomes else m


def main(argv: list[str] | None = None) -> None:
    from dap_train.data.scene_format import read_scenes, shard_paths

    ap = argparse.ArgumentParser(prog="python -m dap_train.eval.open_loop.metrics", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--split", default="test")
    ap.add_argument("--model", type=Path, help="a pipeline output folder (checkpoint.pt); baseline only without")
    ap.add_argument("--limit", type=int, default=None)
    a = ap.parse_args(argv)
    samples = [s for p in shard_paths(a.data, a.split) for s in read_scenes(p)][: a.limit]
    if not samples:
        ap.error(f"no {a.split} scenes under {a.data}")
    res = {b: evaluate_baseline(samples, baseline=b) for b in BASELINES}
    if a.model:
        from dap_train.model.decode import TorchBackend
        from dap_train.train.run_files import load_model

        cfg, vq, pl = load_model(a.model)
        res["planner"] = evaluate_planner(cfg, vq, TorchBackend(pl), samples)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
