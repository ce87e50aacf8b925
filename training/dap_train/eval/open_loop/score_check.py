"""Open-loop metrics of planned trajectories against a scene shard's ground truth, written
independently of the Rust scorer (`dap-cli score`, src/client/score/) from docs/SCORING.md, so
that each checks the other: `python -m dap_train.eval.open_loop.score_check --out DIR --scenes SHARD…`
recomputes every metric from DIR/predictions.jsonl and compares it to DIR/report.json.
"""
from __future__ import annotations

import argparse
import json
import math
from dataclasses import dataclass

import numpy as np

from dap_train.data.scene_format import decode, iter_records

# NAVSIM's comfort bounds.
MIN_LON_ACCEL, MAX_LON_ACCEL = -4.05, 2.40
MAX_ABS_LAT_ACCEL, MAX_ABS_LON_JERK = 4.89, 4.13
MAX_ABS_YAW_RATE, MAX_ABS_YAW_ACCEL = 0.95, 1.93
HORIZONS = (1, 2, 3, 4)
COMMANDS = {0: "unspecified", 1: "left", 2: "straight", 3: "right"}


def wrap(a: float) -> float:
    w = math.fmod(a, 2 * math.pi)
    if w > math.pi:
        w -= 2 * math.pi
    elif w <= -math.pi:
        w += 2 * math.pi
    return w


def corners(x, y, yaw, length, width):
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    for a, b in ((length / 2, width / 2), (-length / 2, width / 2), (-length / 2, -width / 2), (length / 2, -width / 2)):
        out.append((x + a * c - b * s, y + a * s + b * c))
    return out


def boxes_overlap(p, q) -> bool:
    """Separating-axis test of two boxes (x, y, yaw, length, width)."""
    cp, cq = corners(*p), corners(*q)
    for yaw in (p[2], q[2]):
        c, s = math.cos(yaw), math.sin(yaw)
        for ax in ((c, s), (-s, c)):
            dp = [u * ax[0] + v * ax[1] for u, v in cp]
            dq = [u * ax[0] + v * ax[1] for u, v in cq]
            if max(dp) < min(dq) or max(dq) < min(dp):
                return False
    return True


def inside(pt, poly) -> bool:
    """Even–odd rule."""
    x, y = pt
    n, hit = len(poly), False
    if n < 3:
        return False
    for i in range(n):
        (ax, ay), (bx, by) = poly[i], poly[i - 1]
        if (ay > y) != (by > y) and x < ax + (y - ay) * (bx - ax) / (by - ay):
            hit = not hit
    return hit


@dataclass
class Truth:
    scene_id: str
    family: str
    command: int
    dt: float
    future: list  # [(t, x, y, yaw)] from the header, in double precision
    times: list
    agents: np.ndarray  # [H+T, N, 6] float64
    valid: np.ndarray
    polygons: list
    ego: tuple


def truth(header: bytes, blob: bytes) -> Truth:
    h = json.loads(header)
    s = decode(header, blob)
    fut = [(float(e["t"]), float(e["pose"]["x"]), float(e["pose"]["y"]), float(e["pose"]["yaw"])) for e in h["ego_future"]]
    polys = [[(float(u), float(v)) for u, v in np.concatenate([ln.left, ln.right[::-1]]).astype(np.float64)] for ln in s.lanes]
    return Truth(s.scene_id, s.family, s.command, s.dt_s, fut, [float(t) for t in h["agents"]["times"]],
                 s.agents.astype(np.float64), s.agent_valid, polys, (s.ego_length, s.ego_width))


def collides(g: Truth, poses) -> bool:
    for t, x, y, yaw in poses:
        ks = [k for k, tk in enumerate(g.times) if abs(tk - t) < 1e-6]
        if not ks:
            continue
        k = ks[0]
        for j in range(g.agents.shape[1]):
            if g.valid[k, j]:
                b = g.agents[k, j]
                if boxes_overlap((x, y, yaw, *g.ego), (b[0], b[1], b[2], b[3], b[4])):
                    return True
    return False


def off_road(g: Truth, poses) -> bool:
    return any(not any(inside((x, y), p) for p in g.polygons) for _, x, y, _ in poses)


def comfort(poses, dt: float) -> dict:
    px = py = pyaw = 0.0
    v, w = [], []
    for _, x, y, yaw in poses:
        v.append(math.hypot(x - px, y - py) / dt)
        w.append(wrap(yaw - pyaw) / dt)
        px, py, pyaw = x, y, yaw
    acc = [(b - a) / dt for a, b in zip(v, v[1:])]
    jerk = [(b - a) / dt for a, b in zip(acc, acc[1:])]
    yacc = [(b - a) / dt for a, b in zip(w, w[1:])]
    mx = lambda xs: max([0.0] + [abs(u) for u in xs])  # noqa: E731
    return {"lon_accel_min": min([0.0] + acc), "lon_accel_max": max([0.0] + acc),
            "lat_accel_max": mx([a * b for a, b in zip(v, w)]), "lon_jerk_max": mx(jerk),
            "yaw_rate_max": mx(w), "yaw_accel_max": mx(yacc)}


def scene_metrics(g: Truth, poses) -> dict:
    poses = [(p["t"], p["x"], p["y"], p["yaw"]) for p in poses]
    assert len(poses) == len(g.future), f"{g.scene_id}: {len(poses)} poses for {len(g.future)} steps"
    l2 = [math.hypot(p[1] - q[1], p[2] - q[2]) for p, q in zip(poses, g.future)]
    he = [abs(wrap(p[3] - q[3])) for p, q in zip(poses, g.future)]
    c = comfort(poses, g.dt)
    ok = (c["lon_accel_min"] >= MIN_LON_ACCEL and c["lon_accel_max"] <= MAX_LON_ACCEL
          and c["lat_accel_max"] <= MAX_ABS_LAT_ACCEL and c["lon_jerk_max"] <= MAX_ABS_LON_JERK
          and c["yaw_rate_max"] <= MAX_ABS_YAW_RATE and c["yaw_accel_max"] <= MAX_ABS_YAW_ACCEL)
    return {"l2": l2, "ade": sum(l2) / len(l2), "fde": l2[-1], "ahe": sum(he) / len(he), "fhe": he[-1],
            "collision": collides(g, poses), "gt_collision": collides(g, g.future),
            "off_road": off_road(g, poses), "gt_off_road": off_road(g, g.future), "comfortable": ok, **c}


def aggregate(ms: list[dict]) -> dict:
    n = len(ms)
    out: dict = {"scenes": n}
    for h in HORIZONS:
        k = 2 * h
        out[f"l2_{h}s"] = sum(m["l2"][k - 1] for m in ms) / n
        out[f"l2_avg_{h}s"] = sum(sum(m["l2"][:k]) / k for m in ms) / n
    for key in ("ade", "fde", "ahe", "fhe"):
        out[key] = sum(m[key] for m in ms) / n
    for name, gt in (("collision", "gt_collision"), ("off_road", "gt_off_road")):
        el = [m for m in ms if not m[gt]]
        out[f"{name}_rate"] = sum(m[name] for m in el) / len(el) if el else None
        out[f"{name}_scenes_excluded"] = n - len(el)
    out["comfort_rate"] = sum(m["comfortable"] for m in ms) / n
    return out


def scene_key(path: str, i: int, occ: int) -> str:
    return f"{path}#{i}" if occ == 0 else f"{path}#{i}~{occ}"


def recompute(out_dir: str, scenes: list[str]) -> tuple[dict, dict]:
    """(report in the layout of report.json's overall/by_command/by_family, per-key metrics)."""
    preds = {}
    with open(f"{out_dir}/predictions.jsonl") as f:
        for line in f:
            p = json.loads(line)
            preds[p["key"]] = p
    per: dict = {}
    groups: dict = {"overall": [], "by_command": {}, "by_family": {}}
    for a, path in enumerate(scenes):
        occ = scenes[:a].count(path)
        for i, (hb, blob) in enumerate(iter_records(path)):
            key = scene_key(path, i, occ)
            if key not in preds:
                continue
            g = truth(hb, blob)
            m = scene_metrics(g, preds[key]["poses"])
            per[key] = m
            groups["overall"].append(m)
            groups["by_command"].setdefault(COMMANDS.get(g.command, f"command_{g.command}"), []).append(m)
            groups["by_family"].setdefault(g.family, []).append(m)
    rep = {"overall": aggregate(groups["overall"]),
           "by_command": {k: aggregate(v) for k, v in groups["by_command"].items()},
           "by_family": {k: aggregate(v) for k, v in groups["by_family"].items()}}
    return rep, per


def compare(ours, theirs, where: str = "", tol: float = 1e-6) -> list[str]:
    """Differences between two JSON-like values (numbers to `tol`)."""
    if isinstance(ours, dict):
        if not isinstance(theirs, dict) or set(ours) != set(theirs):
            return [f"{where}: keys {sorted(ours)} vs {sorted(theirs) if isinstance(theirs, dict) else theirs}"]
        return [d for k in ours for d in compare(ours[k], theirs[k], f"{where}.{k}", tol)]
    if isinstance(ours, (int, float)) and not isinstance(ours, bool) and isinstance(theirs, (int, float)):
        return [] if abs(ours - theirs) <= tol else [f"{where}: {ours} vs {theirs}"]
    return [] if ours == theirs else [f"{where}: {ours} vs {theirs}"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", required=True, help="the --out directory of dap-cli score")
    ap.add_argument("--scenes", nargs="+", required=True, help="the --scenes paths, in the same order")
    args = ap.parse_args()
    rep, _ = recompute(args.out, args.scenes)
    with open(f"{args.out}/report.json") as f:
        theirs = json.load(f)
    diffs = [d for k in rep for d in compare(rep[k], theirs[k], k)]
    print("\n".join(diffs) if diffs else "report.json matches the recomputed metrics")
    raise SystemExit(1 if diffs else 0)


if __name__ == "__main__":
    main()
