"""The training sequences: every train scene as the tokenizer's codes and the κ–a tokens, in one
SequenceBatch, and a cache of them shared by the runs that tokenize the same scenes alike.

Tokenizing 30,000 v2 scenes takes about 16 minutes on 2 cores, as long as a stage. A DAgger round
(`pipeline --init-from OUT --extra-data DIR`) keeps the earlier run's VQ-VAE, so its logged scenes
tokenize to exactly what the earlier run's did: only DIR's relabelled states are new. The cache
holds one entry per source (the logged data with its val sequences, and each extra directory), under
~/.cache/dap/sequences/<key>.pt, the key being everything the tokens follow from: the VQ-VAE's
weights, the model configuration (less its name), the source's split summaries, the scene limit,
the reward and the counterfactual settings.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict
from pathlib import Path

import torch

from dap_train.config import ModelConfig
from dap_train.data.scene_format import shard_paths
from dap_train.model.vqvae import VQVAE
from dap_train.train.bc import SequenceBatch, save_atomic
from dap_train.train.counterfactual import CounterfactualSpec
from dap_train.train.rewards import RewardConfig
from dap_train.train.run_files import count_split, iter_split, read_split

VAL_SEQUENCES = 512


def sequence_cache_root() -> Path:
    return Path(os.environ.get("DAP_CACHE", Path.home() / ".cache" / "dap")) / "sequences"


def weights_digest(module: torch.nn.Module) -> str:
    """sha256 over the module's parameters and buffers, by name."""
    h = hashlib.sha256()
    for k, v in sorted(module.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def source_key(cfg: ModelConfig, vq_digest: str, source: Path, limit: int | None, reward: RewardConfig,
               counterfactual: CounterfactualSpec | None, with_val: bool) -> str:
    # The split summaries (data.generate's, naming shards, counts and seeds) where written, and the
    # shards' names and sizes in any case.
    summaries = {sp: (source / f"{sp}.json").read_text() for sp in ("train", "val")
                 if (source / f"{sp}.json").exists()}
    summaries["shards"] = [(f.name, f.stat().st_size) for sp in ("train", "val") for f in shard_paths(source, sp)]
    model = {k: v for k, v in asdict(cfg).items() if k != "name"}
    key = json.dumps({"model": model, "vq": vq_digest, "splits": summaries, "limit": limit, "reward": asdict(reward),
                      "counterfactual": None if counterfactual is None else asdict(counterfactual),
                      "val": VAL_SEQUENCES if with_val else 0}, sort_keys=True, default=str)
    return hashlib.sha256(key.encode()).hexdigest()[:16]


def tokenize_split(cfg: ModelConfig, vq: VQVAE, source: Path, limit: int | None, reward: RewardConfig,
                   counterfactual: CounterfactualSpec | None, chunk: int = 1000) -> SequenceBatch:
    """One source's train split as one SequenceBatch, built a chunk of scenes at a time so that
    only the token ids, the BEV codes and the rewards (and the counterfactual targets) stay in
    memory, not the rasters."""
    parts, buf = [], []
    for s in iter_split(source, "train", limit):
        buf.append(s)
        if len(buf) == chunk:
            parts.append(SequenceBatch.from_samples(cfg, vq, buf, reward, counterfactual))
            buf = []
    if buf:
        parts.append(SequenceBatch.from_samples(cfg, vq, buf, reward, counterfactual))
    return SequenceBatch.concat(parts)


def training_sequences(cfg: ModelConfig, vq: VQVAE, data: Path, limit: int | None, reward: RewardConfig,
                       counterfactual: CounterfactualSpec | None = None, extra: tuple[Path, ...] = (),
                       val: bool = False, cache: Path | None = None, log=print
                       ) -> tuple[SequenceBatch, SequenceBatch | None, float]:
    """The train split of `data` (its first `limit` scenes) and the whole train split of each
    `extra` directory, concatenated in that order; with `val`, also the first VAL_SEQUENCES val
    scenes of `data` (None when it has no val split). The seconds returned are the tokenizing
    time, a cached source counting the time it took when built. With `cache` (a folder), each
    source is read from there when its key is, and kept there when built."""
    digest = weights_digest(vq) if cache is not None else ""
    parts, val_sb, wall = [], None, 0.0
    for i, source in enumerate((data, *extra)):
        base = i == 0
        lim = limit if base else None
        path = None
        if cache is not None:
            path = cache / f"{source_key(cfg, digest, source, lim, reward, counterfactual, base and val)}.pt"
            if path.exists():
                sb, v_sb, w = torch.load(path, weights_only=False)
                log(f"training sequences of {source} from {path}")
                parts.append(sb)
                val_sb = v_sb if base else val_sb
                wall += w
                continue
        t = time.time()
        sb = tokenize_split(cfg, vq, source, lim, reward, counterfactual)
        v_sb = None
        if base and val and count_split(source, "val", 1):
            v_sb = SequenceBatch.from_samples(cfg, vq, read_split(source, "val", VAL_SEQUENCES), reward)
        w = round(time.time() - t, 1)
        if path is not None:
            cache.mkdir(parents=True, exist_ok=True)
            save_atomic((sb, v_sb, w), path)
        parts.append(sb)
        val_sb = v_sb if base else val_sb
        wall += w
    return (parts[0] if len(parts) == 1 else SequenceBatch.concat(parts)), val_sb, round(wall, 1)
