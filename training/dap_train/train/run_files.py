"""A training run's files: the scene splits it reads, and the checkpoint, graphs and parity check
it writes (OUT/checkpoint.pt, the shipped variant's graphs and manifest in OUT, the others under
OUT/ablations/<variant>/). Shared by the pipeline (dap_train.train.pipeline) and by the rescoring of a
finished run (dap_train.eval.open_loop.scoring)."""
from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from dap_train.config import ActionSpec, ModelConfig, RasterSpec
from dap_train.export.onnx import export_model
from dap_train.model.action_tokens import ActionTokenizer
from dap_train.model.decode import OrtBackend, TorchBackend, decode, encode_scene_codes
from dap_train.model.layout import Layout
from dap_train.model.planner import Planner
from dap_train.model.vqvae import VQVAE


def config_from_dict(d: dict) -> ModelConfig:
    """Inverse of ModelConfig.to_dict (tuples and the nested specs restored)."""
    d = dict(d)
    r = dict(d.pop("raster"))
    r["channels"] = tuple(r["channels"])
    # A configuration saved before the grid had `centred` used the legacy grid.
    a = dict(d.pop("actions"))
    a.setdefault("centred", False)
    a = ActionSpec(**a)
    return ModelConfig(**{**d, "raster": RasterSpec(**r), "actions": a, "vq_channels": tuple(d["vq_channels"]),
                          "vq_strides": tuple(tuple(p) for p in d.get("vq_strides", ())),
                          "ego_features": tuple(d.get("ego_features", ()))})


def read_checkpoint(model_dir: Path) -> tuple[dict, ModelConfig, VQVAE]:
    """A pipeline output's checkpoint.pt, its configuration and its VQ-VAE."""
    ck = torch.load(Path(model_dir) / "checkpoint.pt", weights_only=True)
    cfg = config_from_dict(ck["config"])
    vq = VQVAE(cfg)
    vq.load_state_dict(ck["vqvae"])
    return ck, cfg, vq.eval()


def planner_from(cfg: ModelConfig, state: dict) -> Planner:
    pl = Planner(cfg)
    pl.load_state_dict(state)
    return pl.eval()


def load_model(model_dir: Path) -> tuple[ModelConfig, VQVAE, Planner]:
    ck, cfg, vq = read_checkpoint(model_dir)
    return cfg, vq, planner_from(cfg, ck["planner"])


def iter_split(data: Path, split: str, limit: int | None = None):
    from dap_train.data.scene_format import read_scenes, shard_paths

    n = 0
    for p in shard_paths(data, split):
        for s in read_scenes(p):
            if limit is not None and n >= limit:
                return
            n += 1
            yield s


def read_split(data: Path, split: str, limit: int | None = None) -> list:
    return list(iter_split(data, split, limit))


def count_split(data: Path, split: str, limit: int | None = None) -> int:
    from dap_train.data.scene_format import iter_records, shard_paths

    n = 0
    for p in shard_paths(data, split):
        for _ in iter_records(p):
            n += 1
            if limit is not None and n >= limit:
                return n
    return n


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


def load_stage1(run_dir: Path, variants: tuple[str, ...]) -> tuple[ModelConfig, VQVAE, dict, dict]:
    """The configuration, VQ-VAE and Stage-I planners (`variants` other than sac_bc) of an earlier
    run in `run_dir` (its checkpoint.pt `stage1` entry), and that run's training.json."""
    path = Path(run_dir) / "checkpoint.pt"
    try:
        ck, cfg, vq = read_checkpoint(run_dir)
    except (OSError, RuntimeError) as e:
        raise SystemExit(f"{path}: cannot read the Stage-I checkpoint: {e}") from e
    stage1 = ck.get("stage1") or {}
    want = [v for v in variants if v != "sac_bc"]
    missing = [v for v in want if v not in stage1]
    if missing:
        raise SystemExit(f"{path}: no Stage-I weights for {missing} (it holds {sorted(stage1)})")
    card_path = Path(run_dir) / "training.json"
    try:
        card = json.loads(card_path.read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"{card_path}: cannot read the earlier run's record: {e}") from e
    return cfg, vq, {v: planner_from(cfg, stage1[v]) for v in want}, card


def run_checkpoint(cfg: ModelConfig, vq: VQVAE, planners: dict, shipped: str) -> dict:
    """checkpoint.pt of a run: the shipped planner, and every variant's weights."""
    return {"config": cfg.to_dict(), "vqvae": vq.state_dict(), "planner": planners[shipped].state_dict(),
            "variant": shipped,
            # Every Stage-I planner, so that Stage II can be trained again on them (--stage1-from).
            "stage1": {v: p.state_dict() for v, p in planners.items() if v != "sac_bc"},
            "variants": {v: p.state_dict() for v, p in planners.items()}}


def export_all(cfg: ModelConfig, vq: VQVAE, planners: dict, shipped: str, out: Path, info: dict) -> None:
    """The shipped variant's graphs and manifest to `out`, every other variant's to
    out/ablations/<variant>/ (named <name>-<variant>)."""
    export_model(cfg, vq, planners[shipped], out, extra={"training": {**info, "variant": shipped}})
    shutil.rmtree(out / "ablations" / shipped, ignore_errors=True)
    for v, pl in planners.items():
        if v != shipped:
            vcfg = replace(cfg, name=f"{cfg.name}-{v.replace('_', '-')}")
            export_model(vcfg, vq, pl, out / "ablations" / v, extra={"training": {**info, "variant": v}})
