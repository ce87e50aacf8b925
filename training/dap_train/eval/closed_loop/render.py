"""A closed-loop episode as a strip of frames (matplotlib): at each 2 Hz tick, the BEV raster the
planner was given with its plan drawn on it and the ego's box, and under it the BEV the model
predicts for +1 s and +2 s (`decode_bev_forecast`: each decoded in the ego frame of its own
future pose); a title with the episode, the planner and how the episode ended, and a legend.

    python -m dap_train.eval.closed_loop.render --model-dir ../models/dap-small --family intersection \\
        --seed 30000000 --ticks 8 --out ../out/closed-loop/frames
    # the first at-fault collision among a row's committed records, its last 8 ticks:
    python -m dap_train.eval.closed_loop.render --model-dir ../models/dap-small \\
        --records ../models/dap-small/closed_loop/dap-small-bc.jsonl --pick collision --ticks 8 \\
        --png ../models/dap-small/closed_loop/collision.png

Writes OUT/FAMILY-sSEED/strip.png and episode.json (or the strip to --png). The episode is run
again through the server with the record's seed and time cap, so it is the recorded episode (the
simulation and greedy decoding are deterministic; the title says whether the end matched).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from dap_train.config import RasterSpec
from dap_train.data.scenarios import PROFILES

# Channel colours (RGB), blended in channel order over black.
COLOURS = {"drivable": (70, 70, 70), "lane_centerline": (210, 210, 210), "lane_divider": (230, 200, 40),
           "vehicles": (60, 140, 255), "ego": (255, 70, 60)}
NAMES = {"drivable": "drivable area", "lane_centerline": "lane centre line", "lane_divider": "lane divider",
         "vehicles": "road users", "ego": "ego"}
PLAN = "#50ff78"
FORECAST_STEPS = (1, 3)  # indices of the 0.5 s steps shown: +1.0 s and +2.0 s


def colour(raster: np.ndarray, channels) -> np.ndarray:
    """uint8 [C, h, w] (0..255, presence or probability) → RGB [h, w, 3]."""
    img = np.zeros(raster.shape[1:] + (3,), np.float64)
    for k, name in enumerate(channels):
        a = raster[k].astype(np.float64)[..., None] / 255.0
        img = img * (1 - a) + a * np.array(COLOURS.get(name, (255, 255, 255)), np.float64)
    return img.clip(0, 255).astype(np.uint8)


def extent(spec: RasterSpec) -> list[float]:
    """imshow extent in metres with x (forward) up and y (left) to the left: the plot's horizontal
    axis is −y, its vertical axis x (row 0 is the front, column 0 the left)."""
    m = spec.meters_per_pixel
    return [-(spec.ego_col + 0.5) * m, (spec.width - 0.5 - spec.ego_col) * m,
            -(spec.height - 0.5 - spec.ego_row) * m, (spec.ego_row + 0.5) * m]


def ego_frame(frame: dict) -> np.ndarray:
    """The tracked plan's path (world frame) in the ego frame of the tick."""
    ex, ey, eyaw, _ = frame["ego"]
    c, s = np.cos(eyaw), np.sin(eyaw)
    p = np.asarray(frame["plan"]) - [ex, ey]
    return np.stack([c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1]], 1)


def draw_strip(frames: list[dict], spec: RasterSpec, title: str, png: Path, box=(5.0, 2.0)) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Rectangle

    rows = 1 + len(FORECAST_STEPS)
    n = len(frames)
    aspect = spec.height / spec.width
    fig, axes = plt.subplots(rows, n, figsize=(1.7 * n + 0.4, 1.7 * aspect * rows + 1.6), dpi=110, squeeze=False)
    ext = extent(spec)
    for j, f in enumerate(frames):
        ax = axes[0, j]
        ax.imshow(colour(f["raster"], spec.channels), extent=ext, interpolation="nearest")
        xy = ego_frame(f)
        ax.plot(-xy[:, 1], xy[:, 0], color=PLAN, lw=1.4)
        ax.plot(-xy[1:, 1], xy[1:, 0], "o", color=PLAN, ms=2.2)
        ax.add_patch(Rectangle((-box[1] / 2, -box[0] / 2), box[1], box[0], fill=False, ec="white", lw=0.8))
        ax.set_title(f"t = {f['t']:.1f} s", fontsize=8)
        fc = f["extra"].get("bev_forecast_raster") or []
        for i, k in enumerate(FORECAST_STEPS):
            a2 = axes[1 + i, j]
            if k < len(fc):
                a2.imshow(colour(fc[k], spec.channels), extent=ext, interpolation="nearest")
            a2.set_title(f"predicted +{(k + 1) * 0.5:.1f} s", fontsize=7)
        for a in axes[:, j]:
            a.set_xticks([])
            a.set_yticks([])
    axes[0, 0].set_ylabel("input BEV + plan", fontsize=8)
    for i, k in enumerate(FORECAST_STEPS):
        axes[1 + i, 0].set_ylabel(f"model's BEV, +{(k + 1) * 0.5:.1f} s", fontsize=8)
    handles = [Patch(color=np.array(COLOURS[c]) / 255.0, label=NAMES.get(c, c)) for c in spec.channels if c in COLOURS]
    handles += [Line2D([], [], color=PLAN, marker="o", ms=3, label="plan (8 poses, 4 s)"),
                Patch(fill=False, ec="black", label="ego box")]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), fontsize=7, frameon=False)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout(rect=(0, 0.06, 1, 0.95))
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, metadata={"Software": None})
    plt.close(fig)


def render_episode(server: str, family: str, seed: int, out: Path, ticks: int, skip_post_tuning: bool = False,
                   max_seconds: float | None = None, last: bool = False, png: Path | None = None,
                   expected: dict | None = None, profile: str = "v1") -> Path:
    """Runs the episode (to `max_seconds`, or for `ticks` ticks) and draws its first (or, with
    `last`, its last) `ticks` ticks; returns the folder of episode.json (the strip is there, or
    at `png`)."""
    from dap_train.eval.closed_loop.planners import DapServer, model_info
    from dap_train.eval.closed_loop.sim import run_episode

    info = model_info(server)
    spec = RasterSpec.from_json(info["raster"])
    p = DapServer(server, label="render", skip_post_tuning=skip_post_tuning, decode_bev_forecast=True)
    try:
        rec = run_episode(p, family, seed, spec, int(info["history_steps"]),
                          max_seconds=max_seconds if max_seconds is not None else ticks * 0.5,
                          record_frames=True, reference_progress_m=None, profile=profile)
    finally:
        p.close()
    frames = rec["_frames"][-ticks:] if last else rec["_frames"][:ticks]
    end = rec["end"]
    detail = rec.get("collision_detail") or {}
    if detail:
        end += f" at t = {detail['t']:.1f} s ({detail['kind']}, {'at fault' if detail['at_fault'] else 'not at fault'})"
    title = f"{family}-cl-s{seed} · {info['name']} {info['version']}" + (" (no post-tuning)" if skip_post_tuning else "")
    title += f" · {end}"
    if expected is not None and (expected.get("end"), expected.get("collision_detail")) != (rec["end"], rec["collision_detail"]):
        title += f" · the record ended {expected.get('end')}"
    d = out / f"{family}-s{seed}"
    d.mkdir(parents=True, exist_ok=True)
    draw_strip(frames, spec, title, png or d / "strip.png")
    summary = {k: v for k, v in rec.items() if not k.startswith("_")}
    (d / "episode.json").write_text(json.dumps(summary, indent=2, allow_nan=True))
    return d


def pick(records: Path, what: str) -> dict:
    recs = [json.loads(x) for x in records.read_text().splitlines() if x.strip()]
    if what == "collision":
        hits = [r for r in recs if r.get("collision_detail") and r["collision_detail"].get("at_fault")]
        hits = hits or [r for r in recs if r.get("end") == "collision"]
    else:
        hits = [r for r in recs if r.get("end") == what]
    if not hits:
        raise SystemExit(f"{records}: no episode ended {what!r}")
    return hits[0]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m dap_train.eval.closed_loop.render", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--server", help="HOST:PORT of a running dap-server")
    g.add_argument("--model-dir", help="start dap-server with this model directory for the run")
    p.add_argument("--server-bin")
    p.add_argument("--family", default="intersection")
    p.add_argument("--seed", type=int, default=30_000_000)
    p.add_argument("--records", type=Path, help="a row's episodes (.jsonl): draw the episode --pick chooses")
    p.add_argument("--pick", default="collision", help="collision (the first at-fault one), or an end reason")
    p.add_argument("--ticks", type=int, default=8, help="2 Hz ticks to draw")
    p.add_argument("--skip-post-tuning", action="store_true")
    p.add_argument("--profile", choices=PROFILES, default="v1",
                   help="the scenarios' traffic profile, as the run that made --records used (v2 for the dap-v2 card)")
    p.add_argument("--out", default="../out/closed-loop/frames")
    p.add_argument("--png", type=Path, help="write the strip here")
    a = p.parse_args(argv)
    family, seed, max_s, last, expected = a.family, a.seed, None, False, None
    if a.records:
        expected = pick(a.records, a.pick)
        family, seed, max_s, last = expected["family"], int(expected["seed"]), float(expected["max_seconds"]), True
    proc, server = None, a.server
    if a.model_dir:
        from dap_train.eval.closed_loop.planners import start_server

        proc, server = start_server(a.model_dir, a.server_bin)
    try:
        d = render_episode(server, family, seed, Path(a.out), a.ticks, a.skip_post_tuning, max_s, last, a.png, expected,
                           a.profile)
    finally:
        if proc is not None:
            proc.kill()
            proc.wait()
    print(a.png or d / "strip.png")


if __name__ == "__main__":
    main()
