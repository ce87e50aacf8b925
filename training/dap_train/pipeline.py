"""The whole training run on simulator scenes, in one command:

    python -m dap_train.data.generate --out DIR --split train --samples N   # and --split test
    python -m dap_train.pipeline --data DIR --out models/NAME --preset tiny|small

Stages: VQ-VAE on every history and future raster of the train split → Stage I behaviour
cloning (train.train_planner, with scheduled sampling) → Stage II offline SAC-BC (sac_bc) with
the rewards of the logged futures → export (export.export_model: the ONNX graphs and
manifest.json) → a check that ONNX Runtime loads the planner and that its greedy tokens equal
PyTorch's on a few scenes → open-loop metrics (eval.open_loop) of the BC and SAC-BC planners and
the constant-velocity baseline on the test split (or val, when there is no test split).
Writes OUT/checkpoint.pt (config, VQ-VAE, planner, critics), the graphs, manifest.json and
OUT/training.json (stage statistics, parity, metrics).
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from .action_tokens import ActionTokenizer
from .config import ActionSpec, ModelConfig, RasterSpec
from .decode import OrtBackend, TorchBackend, decode, encode_scene_codes
from .eval.open_loop import evaluate_baseline, evaluate_planner
from .export import export_model
from .layout import Layout
from .planner import Planner
from .rewards import RewardConfig
from .sac_bc import CriticHeads, SACBCConfig, train_sac_bc
from .train import SequenceBatch, train_planner, train_vqvae
from .vqvae import VQVAE


@dataclass(frozen=True)
class Preset:
    model: dict  # ModelConfig overrides
    vq_steps: int
    bc_steps: int
    sac_steps: int
    batch: int
    bc_lr: float = 1e-3
    max_train: int | None = None
    eval_scenes: int = 64
    parity_scenes: int = 4


PRESETS = {
    "tiny": Preset(model=dict(codebook_size=32, code_dim=8, vq_channels=(8, 8, 8), n_layers=1, n_heads=2, d_model=32,
                              n_experts=2, expert_top_k=1, d_expert=32),
                   vq_steps=40, bc_steps=12, sac_steps=6, batch=4, eval_scenes=8, parity_scenes=2),
    "small": Preset(model={}, vq_steps=3000, bc_steps=4000, sac_steps=1500, batch=16, eval_scenes=512),
}


def config_from_dict(d: dict) -> ModelConfig:
    """Inverse of ModelConfig.to_dict (tuples and the nested specs restored)."""
    d = dict(d)
    r = dict(d.pop("raster"))
    r["channels"] = tuple(r["channels"])
    a = ActionSpec(**d.pop("actions"))
    return ModelConfig(**{**d, "raster": RasterSpec(**r), "actions": a, "vq_channels": tuple(d["vq_channels"])})


def load_model(model_dir: Path) -> tuple[ModelConfig, VQVAE, Planner]:
    ck = torch.load(Path(model_dir) / "checkpoint.pt", weights_only=True)
    cfg = config_from_dict(ck["config"])
    vq, pl = VQVAE(cfg), Planner(cfg)
    vq.load_state_dict(ck["vqvae"])
    pl.load_state_dict(ck["planner"])
    return cfg, vq.eval(), pl.eval()


def _read_split(data: Path, split: str, limit: int | None = None) -> list:
    from .data.scene_format import read_scenes, shard_paths

    out = []
    for p in shard_paths(data, split):
        for s in read_scenes(p):
            out.append(s)
            if limit is not None and len(out) >= limit:
                return out
    return out


def config_for_data(preset: Preset, sample, name: str) -> ModelConfig:
    """The preset's model on the data's layout (history, horizon, dt and raster come from the scenes)."""
    cfg = replace(ModelConfig(), name=name, history_steps=len(sample.history), horizon_steps=len(sample.future),
                  dt_s=float(sample.dt_s), raster=sample.raster, **preset.model)
    cfg.validate()
    return cfg


def check_parity(cfg: ModelConfig, vq: VQVAE, planner: Planner, out: Path, samples: list) -> dict:
    """Greedy tokens of PyTorch and of the exported planner in ONNX Runtime on `samples`; rows whose
    smallest top-2 logit gap is under 1e-3 may legitimately differ and are reported, not failed."""
    lay, tok = Layout(cfg), ActionTokenizer(cfg.actions, cfg.dt_s)
    scenes = [s.to_scene() for s in samples]
    codes = encode_scene_codes(vq, scenes)
    ref = decode(TorchBackend(planner), lay, tok, scenes, codes)
    onx = decode(OrtBackend(str(out / "planner.onnx")), lay, tok, scenes, codes)
    equal, near_ties, max_diff = 0, 0, 0.0
    for r, o in zip(ref, onx):
        same = (r.action_tokens == o.action_tokens).all() and (r.bev_tokens == o.bev_tokens).all()
        max_diff = max(max_diff, float(np.abs(r.action_logits - o.action_logits).max()))
        if same:
            equal += 1
        elif r.min_margin < 1e-3:
            near_ties += 1
        else:
            raise AssertionError(f"ONNX Runtime tokens differ from PyTorch's (margin {r.min_margin:.2e})")
    return {"scenes": len(scenes), "equal": equal, "near_ties": near_ties, "max_action_logit_diff": max_diff}


def run(data: Path, out: Path, preset_name: str, seed: int = 0, log=print) -> dict:
    preset = PRESETS[preset_name]
    t0 = time.time()
    torch.manual_seed(seed)
    train = _read_split(data, "train", preset.max_train)
    if not train:
        raise SystemExit(f"no train scenes under {data}")
    test = _read_split(data, "test", preset.eval_scenes) or _read_split(data, "val", preset.eval_scenes)
    eval_split = "test" if _read_split(data, "test", 1) else "val"
    if not test:
        test, eval_split = train[: preset.eval_scenes], "train"
    cfg = config_for_data(preset, train[0], out.name)
    log(f"{len(train)} train scenes, {len(test)} {eval_split} scenes; {cfg.name}: M={cfg.bev_tokens}, "
        f"T={cfg.horizon_steps}, H={cfg.history_steps}")

    vq = VQVAE(cfg)
    frames = np.concatenate([np.concatenate([s.bev, s.bev_future]) for s in train])
    vq_stats = train_vqvae(cfg, vq, torch.from_numpy(frames.astype(np.float32) / 255.0), preset.vq_steps,
                           batch=min(64, len(frames)), seed=seed, log=log)
    sb = SequenceBatch.from_samples(cfg, vq, train, RewardConfig())
    planner = Planner(cfg)
    bc_stats = train_planner(planner, sb, preset.bc_steps, batch=preset.batch, lr=preset.bc_lr, seed=seed, log=log)
    metrics = {"constant_velocity": evaluate_baseline(test),
               "bc": evaluate_planner(cfg, vq, TorchBackend(planner), test)}
    critics, sac_stats = train_sac_bc(planner, sb, preset.sac_steps, batch=preset.batch, cfg=SACBCConfig(),
                                      critics=CriticHeads.for_planner(planner), seed=seed, log=log)
    metrics["sac_bc"] = evaluate_planner(cfg, vq, TorchBackend(planner), test)

    out.mkdir(parents=True, exist_ok=True)
    torch.save({"config": cfg.to_dict(), "vqvae": vq.state_dict(), "planner": planner.state_dict(),
                "critics": critics.state_dict()}, out / "checkpoint.pt")
    card = {"preset": preset_name, "seed": seed, "data": str(data), "train_scenes": len(train),
            "eval_split": eval_split, "eval_scenes": len(test), "vq_steps": preset.vq_steps,
            "bc_steps": preset.bc_steps, "sac_steps": preset.sac_steps, "batch": preset.batch,
            "vqvae": vq_stats, "bc_final_losses": bc_stats, "sac_bc_final_losses": sac_stats,
            "mean_logged_reward": float(sb.rewards.mean())}
    export_model(cfg, vq, planner, out, extra={"training": {k: card[k] for k in ("preset", "train_scenes", "seed")}})
    card["parity"] = check_parity(cfg, vq, planner, out, test[: preset.parity_scenes])
    card["open_loop"] = metrics
    card["elapsed_s"] = round(time.time() - t0, 1)
    (out / "training.json").write_text(json.dumps(card, indent=1) + "\n")
    log(f"done in {card['elapsed_s']} s → {out}; parity {card['parity']}")
    return card


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--preset", choices=sorted(PRESETS), default="tiny")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    run(a.data, a.out, a.preset, a.seed)


if __name__ == "__main__":
    main()
