"""Generates a split of simulator scenes into shards.

    python -m dap_train.data.generate --out DIR --split train --samples 50000 --workers 2

Episode e of a split has the seed SPLIT_SEEDS[split] + e and the family FAMILIES[e mod 4]; its
samples come out in order and the first --samples of them are kept, so the output depends on
the split and the count only (not on --workers). Splits draw from disjoint seed ranges.
Writes DIR/{split}-00000.dapscene, … (--shard-size records each) and DIR/{split}.json (counts,
seeds, raster spec, timing).
"""
from __future__ import annotations

import argparse
import collections
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

from tqdm import tqdm

from dap_train.config import ModelConfig
from dap_train.data.episode import generate_episode
from dap_train.data.scenarios import FAMILIES, FAMILY_STRIDE, LOG_HZ, SIM_HZ
from dap_train.data.scene_format import EXTENSION, FORMAT_VERSION, SceneWriter, encode

SEEDS_PER_SPLIT = 10_000_000
SPLIT_SEEDS = {"train": 0, "val": SEEDS_PER_SPLIT, "test": 2 * SEEDS_PER_SPLIT}


def episode_plan(split: str, episode: int, families: tuple[str, ...] = FAMILIES) -> tuple[str, int]:
    if split not in SPLIT_SEEDS:
        raise ValueError(f"unknown split {split!r}, expected one of {sorted(SPLIT_SEEDS)}")
    if not 0 <= episode < SEEDS_PER_SPLIT:
        raise ValueError(f"episode {episode} outside the split's seed range")
    return families[episode % len(families)], SPLIT_SEEDS[split] + episode


def _work(job: tuple[str, int, str, int | None]) -> list[tuple[bytes, str, int]]:
    family, seed, split, stride = job
    cfg = ModelConfig()
    return [(encode(s), s.family, s.command) for s in generate_episode(cfg, family, seed, split, stride)]


def _ordered_results(jobs, workers: int):
    """Results of `jobs` in order, at most 4 × workers in flight (the job list is unbounded)."""
    if workers <= 1:
        for j in jobs:
            yield _work(j)
        return
    # fork keeps start-up cheap (no re-import of highway-env per worker); spawn elsewhere.
    ctx = mp.get_context("fork" if sys.platform.startswith("linux") else "spawn")
    with ctx.Pool(workers) as pool:
        pending = collections.deque()
        it = iter(jobs)
        for j in it:
            pending.append(pool.apply_async(_work, (j,)))
            if len(pending) >= 4 * workers:
                break
        while pending:
            yield pending.popleft().get()
            for j in it:
                pending.append(pool.apply_async(_work, (j,)))
                break


def generate(out: Path, split: str, samples: int, workers: int, shard_size: int = 2000, stride: int | None = None,
             families: tuple[str, ...] = FAMILIES, progress: bool = True) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob(f"{split}-*{EXTENSION}"):
        old.unlink()  # a shorter run must not leave the shards of a longer one behind
    t0 = time.time()
    jobs = ((*episode_plan(split, e, families), split, stride) for e in range(SEEDS_PER_SPLIT))
    fam = collections.Counter()
    cmd = collections.Counter()
    writer, shards, written, episodes = None, [], 0, 0
    bar = tqdm(total=samples, unit="scene", disable=not progress, smoothing=0.05)
    results = _ordered_results(jobs, workers)
    try:
        for recs in results:
            episodes += 1
            for rec, family, command in recs:
                if written == samples:
                    break
                if writer is None or writer.count == shard_size:
                    if writer is not None:
                        writer.close()
                    path = out / f"{split}-{len(shards):05d}{EXTENSION}"
                    writer = SceneWriter(path)
                    shards.append(path.name)
                writer.write_record(rec)
                written += 1
                fam[family] += 1
                cmd[command] += 1
                bar.update(1)
            if written == samples:
                break
    finally:
        results.close()  # stops the pool now, not when the generator is collected
        bar.close()
        if writer is not None:
            writer.close()
    elapsed = time.time() - t0
    cfg = ModelConfig()
    summary = {
        "format_version": FORMAT_VERSION, "split": split, "samples": written, "episodes": episodes,
        "seeds": [SPLIT_SEEDS[split], SPLIT_SEEDS[split] + episodes - 1],
        "stride_frames": stride or FAMILY_STRIDE,
        "families": dict(sorted(fam.items())), "commands": {str(k): v for k, v in sorted(cmd.items())},
        "shards": shards, "sim_hz": SIM_HZ, "log_hz": LOG_HZ,
        "history_steps": cfg.history_steps, "horizon_steps": cfg.horizon_steps, "dt_s": cfg.dt_s,
        "raster": cfg.raster.to_json(),
        "workers": workers, "elapsed_s": round(elapsed, 1),
        "samples_per_s": round(written / elapsed, 2) if elapsed > 0 else None,
    }
    (out / f"{split}.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--split", choices=sorted(SPLIT_SEEDS), required=True)
    ap.add_argument("--samples", type=int, required=True)
    ap.add_argument("--workers", type=int, default=max(1, (os.cpu_count() or 1)))
    ap.add_argument("--shard-size", type=int, default=2000)
    ap.add_argument("--stride", type=int, default=None,
                    help="log frames (0.5 s each) between consecutive samples of an episode (default: per family)")
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    fams = tuple(f for f in a.families.split(",") if f)
    unknown = [f for f in fams if f not in FAMILIES]
    if unknown or not fams:
        ap.error(f"unknown families {unknown}, expected some of {','.join(FAMILIES)}")
    if a.samples < 1 or a.shard_size < 1 or (a.stride is not None and a.stride < 1):
        ap.error("--samples, --shard-size and --stride must be positive")
    s = generate(a.out, a.split, a.samples, a.workers, a.shard_size, a.stride, fams, progress=not a.quiet)
    print(f"{s['samples']} {a.split} scenes from {s['episodes']} episodes in {s['elapsed_s']} s "
          f"({s['samples_per_s']} scenes/s, {a.workers} workers) → {a.out}; families {s['families']}, "
          f"commands {s['commands']}")


if __name__ == "__main__":
    main()
