"""Chooses the BEV tokenizer by measurement: trains VQ-VAE candidates (latent grid, codebook size,
the vehicles channel's loss) on raster frames of the train split and scores each on the val
split, never on test:

    python -m dap_train.train.vq_sweep --data DIR --out RECORD.json [--candidates a,b] [--steps N]

Per candidate: reconstruction IoU per channel, the share of other vehicles within 40 m that the
reconstruction finds (train.bc.vehicles_found), codebook use, M (tokens per frame) and the
wall time. The record is JSON; each candidate's result is written as soon as it is measured and
a rerun skips the candidates already in the record with the same settings (resumable).
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from dap_train.config import ModelConfig
from dap_train.model.vqvae import VQVAE
from dap_train.train.bc import codebook_stats, reconstruction_iou, train_vqvae, vehicles_found
from dap_train.train.pipeline import vq_frames
from dap_train.train.run_files import count_split, iter_split

# name → ModelConfig overrides. "v1" is dap-small's tokenizer.
CANDIDATES = {
    "v1": dict(codebook_size=256),
    "grid16x4_k1024": dict(codebook_size=1024, vq_strides=((2, 2), (2, 2), (2, 1))),
    "grid16x4_k1024_veh": dict(codebook_size=1024, vq_strides=((2, 2), (2, 2), (2, 1)), vq_vehicle_weight=3.0,
                               vq_vehicle_dice=1.0),
    "grid16x8_k1024_veh": dict(codebook_size=1024, vq_channels=(32, 64), vq_strides=((2, 2), (2, 2)),
                               vq_vehicle_weight=3.0, vq_vehicle_dice=1.0),
}


def val_frames(data: Path, n: int, seed: int) -> np.ndarray:
    """Up to n raster frames of the val split, history and future frames alike, one per scene in turn."""
    rng = np.random.default_rng(seed)
    out = []
    for s in iter_split(data, "val"):
        frames = np.concatenate([s.bev, s.bev_future]) if s.bev_future is not None and len(s.bev_future) else s.bev
        out.append(frames[rng.integers(0, len(frames))])
        if len(out) == n:
            break
    return np.stack(out)


def measure(cfg: ModelConfig, vq: VQVAE, frames: np.ndarray) -> dict:
    x = torch.from_numpy(frames).float() / 255.0
    with torch.no_grad():
        codes = torch.cat([vq.encode(x[i:i + 256]) for i in range(0, len(x), 256)])
    iou = dict(zip(cfg.raster.channels, reconstruction_iou(vq, x)))
    return {"iou": iou, "vehicles_found": vehicles_found(vq, x), **codebook_stats(codes, cfg.codebook_size)}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--candidates", default=",".join(CANDIDATES))
    ap.add_argument("--steps", type=int, default=1200)
    ap.add_argument("--train-scenes", type=int, default=4000)
    ap.add_argument("--frames", type=int, default=30_000)
    ap.add_argument("--val-frames", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None)
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    names = [c for c in a.candidates.split(",") if c]
    unknown = [c for c in names if c not in CANDIDATES]
    if unknown:
        ap.error(f"unknown candidates {unknown}, expected some of {','.join(CANDIDATES)}")
    n_train = count_split(a.data, "train", a.train_scenes)
    if not n_train or not count_split(a.data, "val", 1):
        raise SystemExit(f"{a.data}: needs train and val shards")
    record = json.loads(a.out.read_text()) if a.out.exists() else {"candidates": {}}
    sample = next(iter_split(a.data, "train", 1))
    base = replace(ModelConfig(), raster=sample.raster, history_steps=len(sample.history),
                   horizon_steps=len(sample.future))
    train = torch.from_numpy(vq_frames(a.data, n_train, a.frames, a.seed, a.train_scenes))
    val = val_frames(a.data, a.val_frames, a.seed)
    settings = {"steps": a.steps, "train_scenes": n_train, "frames": int(train.shape[0]), "val_frames": len(val),
                "seed": a.seed}
    for name in names:
        cfg = replace(base, **CANDIDATES[name])
        cfg.validate()
        key = {**settings, "config": {k: v for k, v in asdict(cfg).items() if k.startswith(("vq_", "codebook", "code_"))}}
        done = record["candidates"].get(name)
        if done and done.get("settings") == json.loads(json.dumps(key)):
            print(f"{name}: already measured")
            continue
        torch.manual_seed(a.seed)
        vq = VQVAE(cfg)
        t0 = time.time()
        train_vqvae(cfg, vq, train, a.steps, seed=a.seed, log=lambda m, n=name: print(f"[{n}] {m}", flush=True))
        res = {"settings": key, "tokens_per_frame": cfg.bev_tokens, "latent_grid": list(cfg.latent_hw),
               "train_s": round(time.time() - t0, 1), "val": measure(cfg, vq, val)}
        record["candidates"][name] = res
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(record, indent=1) + "\n")
        v = res["val"]
        print(f"{name}: M={cfg.bev_tokens} vehicles IoU {v['iou']['vehicles']:.3f}, found "
              f"{v['vehicles_found']['share_found']} (precision {v['vehicles_found']['precision']}), {res['train_s']} s", flush=True)


if __name__ == "__main__":
    main()
