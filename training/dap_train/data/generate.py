"""Generates a split of simulator scenes into shards.

    python -m dap_train.data.generate --out DIR --split train --samples 50000 --workers 2

Episode e of a split has the seed SPLIT_SEEDS[split] + e and the family families[e mod n]; its
samples come out in order and the first --samples of them are kept, so the output depends on
the split, the count, the families and the traffic profile only (not on --workers). Splits draw
from disjoint seed ranges. Writes DIR/{split}-00000.dapscene, … (--shard-size records each) and
DIR/{split}.json (counts, seeds, raster spec, timing).

Resumable: DIR/{split}.progress.json records every finished shard and where the next one starts
(episode, samples of it already written). With --resume, a run with the same settings keeps
those shards and continues from there; the result is the same bytes as an uninterrupted run.
The count may change: --resume with another --samples, not below what was written, and otherwise
the same settings keeps what was written and goes on to the new count.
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
from dap_train.data.scenarios import ALL_FAMILIES, FAMILIES, FAMILY_STRIDE, LOG_HZ, PROFILES, SIM_HZ
from dap_train.data.scene_format import EXTENSION, FORMAT_VERSION, SceneWriter, encode

SEEDS_PER_SPLIT = 10_000_000
SPLIT_SEEDS = {"train": 0, "val": SEEDS_PER_SPLIT, "test": 2 * SEEDS_PER_SPLIT}


def episode_plan(split: str, episode: int, families: tuple[str, ...] = FAMILIES) -> tuple[str, int]:
    if split not in SPLIT_SEEDS:
        raise ValueError(f"unknown split {split!r}, expected one of {sorted(SPLIT_SEEDS)}")
    if not 0 <= episode < SEEDS_PER_SPLIT:
        raise ValueError(f"episode {episode} outside the split's seed range")
    return families[episode % len(families)], SPLIT_SEEDS[split] + episode


def _work(job: tuple[str, int, str, int | None, str]) -> list[tuple[bytes, str, int]]:
    family, seed, split, stride, profile = job
    cfg = ModelConfig()
    return [(encode(s), s.family, s.command) for s in generate_episode(cfg, family, seed, split, stride, profile)]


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


def _settings(split: str, samples: int, shard_size: int, stride: int | None, families, profile: str) -> dict:
    return {"format_version": FORMAT_VERSION, "split": split, "samples": samples, "shard_size": shard_size,
            "stride": stride, "families": list(families), "profile": profile}


def _resumable(old: dict, settings: dict) -> bool:
    """Whether an earlier run's progress record can be continued under `settings`: the same
    settings, or the same but for a count of samples at least what it wrote. Episodes are
    generated in seed order whatever the count, so a split made in two runs (8,000 samples, then
    --samples 16000) has the same scenes in the same order as one made at once, and the same shards
    when the first count filled whole shards."""
    s = old.get("settings")
    if not isinstance(s, dict):
        return False
    same_but_count = {**s, "samples": settings["samples"]} == settings
    return same_but_count and int(old.get("written", 0)) <= settings["samples"]


def generate(out: Path, split: str, samples: int, workers: int, shard_size: int = 2000, stride: int | None = None,
             families: tuple[str, ...] = FAMILIES, progress: bool = True, profile: str = "v1",
             resume: bool = False) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    settings = _settings(split, samples, shard_size, stride, families, profile)
    progress_path = out / f"{split}.progress.json"
    state = {"settings": settings, "shards": [], "written": 0, "episodes": 0, "next_episode": 0, "skip": 0,
             "families": {}, "commands": {}, "elapsed_s": 0.0}
    if resume and progress_path.exists():
        try:
            old = json.loads(progress_path.read_text())
        except (OSError, ValueError) as e:
            raise SystemExit(f"{progress_path}: unreadable progress record ({e}); remove it to start over")
        if _resumable(old, settings) and all((out / n).exists() for n in old.get("shards", [])):
            state = {**old, "settings": settings}
    keep = set(state["shards"])
    for old_shard in [*out.glob(f"{split}-*{EXTENSION}"), *out.glob(f"{split}-*{EXTENSION}.part")]:
        if old_shard.name not in keep:
            old_shard.unlink()  # a shorter or killed run must not leave other shards (or a partial one) behind
    if not keep:
        progress_path.unlink(missing_ok=True)
    t0 = time.time() - float(state["elapsed_s"])
    first = int(state["next_episode"])
    jobs = ((*episode_plan(split, e, families), split, stride, profile) for e in range(first, SEEDS_PER_SPLIT))
    fam = collections.Counter(state["families"])
    cmd = collections.Counter({int(k): v for k, v in state["commands"].items()})
    shards, written, episodes = list(state["shards"]), int(state["written"]), int(state["episodes"])
    skip = int(state["skip"])
    writer = None
    bar = tqdm(total=samples, initial=written, unit="scene", disable=not progress, smoothing=0.05)
    results = _ordered_results(jobs, workers)

    def checkpoint(next_episode: int, next_skip: int) -> None:
        """Called when a shard is complete: the shards so far are final."""
        rec = {"settings": settings, "shards": shards, "written": written, "episodes": episodes,
               "next_episode": next_episode, "skip": next_skip, "families": dict(fam),
               "commands": {str(k): v for k, v in cmd.items()}, "elapsed_s": round(time.time() - t0, 1)}
        tmp = progress_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(rec, indent=1) + "\n")
        tmp.replace(progress_path)

    try:
        for e, recs in enumerate(results, start=first):
            if written == samples:
                break
            episodes = e + 1
            for j, (rec, family, command) in enumerate(recs):
                if j < skip:
                    continue  # written before a resume
                if writer is None:
                    path = out / f"{split}-{len(shards):05d}{EXTENSION}"
                    writer = SceneWriter(path)
                    shards.append(path.name)
                writer.write_record(rec)
                written += 1
                fam[family] += 1
                cmd[command] += 1
                bar.update(1)
                if writer.count == shard_size or written == samples:
                    writer.close()
                    writer = None
                    checkpoint(e, j + 1)
                if written == samples:
                    break
            skip = 0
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
        "stride_frames": stride or {f: FAMILY_STRIDE[f] for f in families},
        "profile": profile, "families_requested": list(families),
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
    ap.add_argument("--families", default=None,
                    help=f"comma-separated, of {','.join(ALL_FAMILIES)} (default: {','.join(FAMILIES)})")
    ap.add_argument("--profile", choices=PROFILES, default="v1",
                    help="traffic profile (scenarios.py): v1 is the data of dap-small, v2 adds driver temperaments, "
                         "lane counts and densities, and the racetrack, u_turn and exit families")
    ap.add_argument("--resume", action="store_true",
                    help="keep the finished shards of an interrupted run with the same settings and continue")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    fams = tuple(f for f in (a.families or ",".join(FAMILIES)).split(",") if f)
    allowed = FAMILIES if a.profile == "v1" else ALL_FAMILIES
    unknown = [f for f in fams if f not in allowed]
    if unknown or not fams:
        ap.error(f"unknown families {unknown} for profile {a.profile}, expected some of {','.join(allowed)}")
    if a.samples < 1 or a.shard_size < 1 or (a.stride is not None and a.stride < 1):
        ap.error("--samples, --shard-size and --stride must be positive")
    s = generate(a.out, a.split, a.samples, a.workers, a.shard_size, a.stride, fams, progress=not a.quiet,
                 profile=a.profile, resume=a.resume)
    print(f"{s['samples']} {a.split} scenes from {s['episodes']} episodes in {s['elapsed_s']} s "
          f"({s['samples_per_s']} scenes/s, {a.workers} workers) → {a.out}; families {s['families']}, "
          f"commands {s['commands']}")


if __name__ == "__main__":
    main()
