"""A closed-loop episode as a strip of PNG frames: at each 2 Hz tick, the BEV raster the planner
was given with its plan drawn on it, and the BEV the model predicts for 1, 2, 3 and 4 s ahead
(`decode_bev_forecast`: each decoded in the ego frame of its own future pose).

    python -m dap_train.eval.closed_loop.render --server 127.0.0.1:50051 --family intersection --seed 30000000 \
        --ticks 12 --out ../out/closed-loop/frames

Writes OUT/FAMILY-sSEED/tick-NN.png and strip.png (the ticks one under the other). Needs
Pillow (the venv has it through highway-env's dependencies).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from dap_train.config import RasterSpec

SCALE = 6
# Channel colours (RGB), blended in channel order over black.
COLOURS = {"drivable": (70, 70, 70), "lane_centerline": (210, 210, 210), "lane_divider": (230, 200, 40),
           "vehicles": (60, 140, 255), "ego": (255, 70, 60)}


def colour(raster: np.ndarray, channels) -> np.ndarray:
    """uint8 [C, h, w] (0..255, presence or probability) → RGB [h, w, 3]."""
    img = np.zeros(raster.shape[1:] + (3,), np.float64)
    for k, name in enumerate(channels):
        a = raster[k].astype(np.float64)[..., None] / 255.0
        img = img * (1 - a) + a * np.array(COLOURS.get(name, (255, 255, 255)), np.float64)
    return img.clip(0, 255).astype(np.uint8)


def panel(raster: np.ndarray, spec: RasterSpec, plan_xy: np.ndarray | None = None, title: str = ""):
    from PIL import Image, ImageDraw

    img = Image.fromarray(colour(raster, spec.channels)).resize((spec.width * SCALE, spec.height * SCALE),
                                                                 Image.NEAREST)
    d = ImageDraw.Draw(img)
    if plan_xy is not None and len(plan_xy):
        pts = [((spec.ego_col - y / spec.meters_per_pixel + 0.5) * SCALE,
                (spec.ego_row - x / spec.meters_per_pixel + 0.5) * SCALE) for x, y in plan_xy]
        d.line(pts, fill=(80, 255, 120), width=2)
        for px, py in pts[1:]:
            d.ellipse([px - 3, py - 3, px + 3, py + 3], outline=(80, 255, 120))
    if title:
        d.text((4, 4), title, fill=(255, 255, 255))
    return img


def render_episode(server: str, family: str, seed: int, out: Path, ticks: int, skip_post_tuning: bool = False) -> Path:
    from PIL import Image

    from dap_train.eval.closed_loop.planners import DapServer, model_info
    from dap_train.eval.closed_loop.sim import run_episode

    info = model_info(server)
    spec = RasterSpec.from_json(info["raster"])
    p = DapServer(server, label="render", skip_post_tuning=skip_post_tuning, decode_bev_forecast=True)
    try:
        rec = run_episode(p, family, seed, spec, int(info["history_steps"]), max_seconds=ticks * 0.5,
                          record_frames=True, reference_progress_m=None)
    finally:
        p.close()
    d = out / f"{family}-s{seed}"
    d.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, f in enumerate(rec["_frames"][:ticks]):
        ex, ey, eyaw, _ = f["ego"]
        c, s = np.cos(eyaw), np.sin(eyaw)
        path = np.asarray(f["plan"]) - [ex, ey]
        plan_xy = np.stack([c * path[:, 0] + s * path[:, 1], -s * path[:, 0] + c * path[:, 1]], 1)
        imgs = [panel(f["raster"], spec, plan_xy, f"t={f['t']:.1f}s")]
        fc = f["extra"].get("bev_forecast_raster") or []
        for k in (1, 3, 5, 7):
            if k < len(fc):
                imgs.append(panel(fc[k], spec, None, f"+{(k + 1) * 0.5:.1f}s"))
        w = sum(im.width for im in imgs) + 4 * (len(imgs) - 1)
        row = Image.new("RGB", (w, imgs[0].height), (20, 20, 20))
        x = 0
        for im in imgs:
            row.paste(im, (x, 0))
            x += im.width + 4
        row.save(d / f"tick-{i:02d}.png")
        rows.append(row)
    if rows:
        strip = Image.new("RGB", (max(r.width for r in rows), sum(r.height + 4 for r in rows)), (20, 20, 20))
        y = 0
        for r in rows:
            strip.paste(r, (0, y))
            y += r.height + 4
        strip.save(d / "strip.png")
    summary = {k: v for k, v in rec.items() if not k.startswith("_")}
    (d / "episode.json").write_text(json.dumps(summary, indent=2, allow_nan=True))
    return d


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m dap_train.eval.closed_loop.render", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--server", required=True)
    p.add_argument("--family", default="intersection")
    p.add_argument("--seed", type=int, default=30_000_000)
    p.add_argument("--ticks", type=int, default=12, help="2 Hz ticks to render (the episode is cut there)")
    p.add_argument("--skip-post-tuning", action="store_true")
    p.add_argument("--out", default="../out/closed-loop/frames")
    a = p.parse_args(argv)
    d = render_episode(a.server, a.family, a.seed, Path(a.out), a.ticks, a.skip_post_tuning)
    print(d)


if __name__ == "__main__":
    main()
