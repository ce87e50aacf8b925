"""Closed-loop evaluation: highway-env drives a planner (the expert, constant velocity, or DAP
through the gRPC server) on held-out seeds of the four scenario families and scores every
episode with the PDMS-style metrics of docs/CLOSED_LOOP.md.

    python -m dap_train.eval.closed_loop.harness --planner expert --episodes 8 --out ../out/closed-loop
    python -m dap_train.eval.closed_loop.harness --planner cv --episodes 8 --out ../out/closed-loop
    python -m dap_train.eval.closed_loop.harness --planner dap --server 127.0.0.1:50051 --label dap-fixture \
        --episodes 8 --out ../out/closed-loop [--skip-post-tuning]
    python -m dap_train.eval.closed_loop.harness --planner dap --server dap.example:443 --tls-ca ca.pem \
        --token-file token --label dap --out ../out/closed-loop     # TLS and the bearer token (dap-cli's flags)
    python -m dap_train.eval.closed_loop.table ../out/closed-loop/*/episodes.jsonl

Results go to OUT/LABEL/episodes.jsonl (one JSON record per episode, appended as each episode
ends, so that `--resume` runs only the episodes a killed run did not finish) and
OUT/LABEL/summary.json (means per family and overall). EP needs the expert's progress on the same seed: it is read
from --reference (an expert run's episodes.jsonl, default OUT/expert/episodes.jsonl when it
exists) or else the expert is run on the seed in the same worker.
"""
from __future__ import annotations

import argparse
import json
import math
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

from dap_train.config import RasterSpec
from dap_train.data.scenarios import ALL_FAMILIES, FAMILIES, PROFILES
from dap_train.eval.closed_loop import metrics as M
from dap_train.eval.closed_loop import sim
from dap_train.eval.closed_loop.planners import PLANNERS, add_connect_args, config_overrides

# Closed-loop seeds: 30 000 000.. are scored for the model card only; recipes are chosen on the
# val seeds 31 000 000.. (`--split val`). The data uses 0.. (train), 10 000 000.. (val) and
# 20 000 000.. (test).
SEED_BASES = {"test": 30_000_000, "val": 31_000_000}
SEED_BASE = SEED_BASES["test"]
DEFAULT_MAX_SECONDS = 30.0

_W: dict = {}


def episode_jobs(families, episodes: int, seed_base: int = SEED_BASE) -> list[tuple[str, int]]:
    """Episode i of every family has seed seed_base + i (a family's own draws are keyed by
    (seed, family), so the families do not share scenes)."""
    return [(f, seed_base + i) for i in range(episodes) for f in families]


def _init(args: dict) -> None:
    from dap_train.eval.closed_loop.planners import make_planner

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _W["args"] = args
    _W["planner"] = make_planner(args["planner"], server=args.get("server"), label=args.get("label"),
                                 model=args.get("model", ""), skip_post_tuning=args.get("skip_post_tuning", False),
                                 connect=args.get("connect"), **args.get("sampling", {}))
    _W["expert"] = make_planner("expert")
    _W["raster"] = RasterSpec.from_json(args["raster"])


def _run(job: tuple[str, int]) -> dict:
    from dap_train.eval.closed_loop.sim import run_episode

    fam, seed = job
    a = _W["args"]
    key = f"{fam}/{seed}"
    ref = a["reference"].get(key)
    try:
        if ref is None and not _W["planner"].native:
            r = run_episode(_W["expert"], fam, seed, _W["raster"], a["history_steps"], a["max_seconds"],
                            profile=a["profile"])
            ref = r["progress_m"]
        rec = run_episode(_W["planner"], fam, seed, _W["raster"], a["history_steps"], a["max_seconds"],
                          reference_progress_m=ref, profile=a["profile"])
    except Exception as e:  # noqa: BLE001 — an episode that fails is reported, not fatal
        rec = {"planner": _W["planner"].label, "family": fam, "seed": seed, "end": "error",
               "error": f"{type(e).__name__}: {e}"}
    rec["label"] = a["label"]
    rec["max_seconds"] = a["max_seconds"]
    return rec


def load_reference(path: Path | None, max_seconds: float) -> dict:
    if path is None or not path.exists():
        return {}
    out = {}
    for line in path.read_text().splitlines():
        r = json.loads(line)
        if r.get("end") == "error":
            continue
        # The same time limit: the same cap, or the scenario's own limit under both caps.
        tl, cap = float(r["time_limit_s"]), float(r.get("max_seconds", math.inf))
        if abs(tl - max_seconds) < 1e-9 or (tl < cap and tl <= max_seconds):
            out[f"{r['family']}/{r['seed']}"] = float(r["progress_m"])
    return out


def summarise(records: list[dict]) -> dict:
    ok = [r for r in records if r.get("end") != "error"]
    out = {"overall": M.aggregate(ok), "errors": len(records) - len(ok), "families": {}}
    for f in ALL_FAMILIES:
        fr = [r for r in ok if r["family"] == f]
        if fr:
            out["families"][f] = M.aggregate(fr)
    ends: dict = {}
    for r in records:
        ends[r.get("end")] = ends.get(r.get("end"), 0) + 1
    out["ends"] = ends
    lat = [r["plan_latency_ms"] for r in ok if r.get("plan_latency_ms") is not None]
    out["plan_latency_ms"] = sum(lat) / len(lat) if lat else None
    return out


RUN_KEYS = ("label", "planner", "model", "skip_post_tuning", "sampling", "seed_base", "max_seconds", "families",
            "history_steps", "model_info", "profile", "tracker", "server_env")


def server_env(args) -> dict | None:
    """The server config overrides (DAP_SECTION__KEY variables and DAP_CONFIG, docs/DEPLOYMENT.md)
    that the server this run starts (--model-dir) inherits; None for none, or for --server."""
    if not getattr(args, "model_dir", None):
        return None
    return config_overrides() or None


def row_label(args) -> str:
    """The row's name and output folder: --label, or the planner's name."""
    return args.label or {"cv": "constant-velocity", "lane-cv": "lane-constant-velocity"}.get(args.planner, args.planner)


def _read_done(path: Path) -> list[dict]:
    """The records of a killed run (a last line cut short is dropped)."""
    out = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                break
    return out


def run(args) -> dict:
    """Runs the episodes; with --model-dir, around a dap-server of its own."""
    if args.planner == "dap" and args.model_dir and not args.server:
        from dap_train.eval.closed_loop.planners import start_server

        proc, args.server = start_server(args.model_dir, args.server_bin, precision=args.precision)
        try:
            # The server of its own is plaintext on loopback, whatever the DAP_CLI_* variables say.
            return _run_all(args, connect={"env": False})
        finally:
            proc.kill()
            proc.wait()
    return _run_all(args)


def _run_all(args, connect: dict | None = None) -> dict:
    out_root = Path(args.out)
    label = row_label(args)
    out_dir = out_root / label
    out_dir.mkdir(parents=True, exist_ok=True)
    info = None
    raster = RasterSpec().to_json()
    history = 4
    if args.planner == "dap":
        from dap_train.eval.closed_loop.planners import connect_options, model_info

        connect = connect if connect is not None else connect_options(args)
        info = model_info(args.server, connect=connect)
        raster, history = info["raster"], int(info["history_steps"])
    ref_path = Path(args.reference) if args.reference else out_root / "expert" / "episodes.jsonl"
    reference = {} if args.planner == "expert" else load_reference(ref_path, args.max_seconds)
    fams = args.families.split(",") if args.families else list(FAMILIES)
    sampling = {}
    if args.num_samples > 1 or args.temperature > 0:
        sampling = {"num_samples": args.num_samples, "temperature": args.temperature, "top_k": args.top_k,
                    "top_p": args.top_p}
    if args.action_decode:
        sampling["action_decode"] = args.action_decode
    jobs = episode_jobs(fams, args.episodes, args.seed_base)
    wargs = {"planner": args.planner, "server": args.server, "label": label, "model": args.model or "",
             "skip_post_tuning": args.skip_post_tuning, "raster": raster, "history_steps": history,
             "max_seconds": args.max_seconds, "reference": reference, "sampling": sampling,
             "connect": connect, "profile": args.profile}
    # What makes two runs the same run: a resumed run must match the killed one.
    this_run = {"label": label, "planner": args.planner, "model": args.model or "", "skip_post_tuning": args.skip_post_tuning,
                "sampling": sampling or None, "seed_base": args.seed_base, "max_seconds": args.max_seconds,
                "families": fams, "history_steps": history,
                # Runs before profiles existed were v1 (a record without the key reads as v1).
                "profile": None if args.profile == "v1" else args.profile,
                "model_info": {k: v for k, v in (info or {}).items() if k != "parameters"} or None,
                "tracker": sim.TRACKER,
                # The server's config overrides (DAP_* variables) when this run starts it.
                "server_env": server_env(args)}
    ep_path, run_path = out_dir / "episodes.jsonl", out_dir / "run.json"
    records, resumed = [], 0
    if args.resume and ep_path.exists():
        before = json.loads(run_path.read_text()) if run_path.exists() else None
        if before is not None and before.get("model_info"):
            # Records from before ModelInfo.precision ran the fp32 planner.
            before["model_info"].setdefault("precision", "fp32")
        if before is not None:
            before.setdefault("tracker", sim.PURE_PURSUIT)  # runs from before the field
        if before is not None and {k: before.get(k) for k in RUN_KEYS} != {k: this_run.get(k) for k in RUN_KEYS}:
            diff = [k for k in RUN_KEYS if before.get(k) != this_run.get(k)]
            raise SystemExit(f"{run_path}: --resume of a different run ({', '.join(diff)} differ); use another --out or --label")
        records = [r for r in _read_done(ep_path) if r.get("end") != "error"]
        resumed = len(records)
        done = {(r["family"], r["seed"]) for r in records}
        jobs = [j for j in jobs if j not in done]
    run_path.write_text(json.dumps(this_run, indent=2))
    t0 = time.time()
    with open(ep_path, "w") as f:
        for r in records:
            f.write(json.dumps(r, allow_nan=True) + "\n")
    if jobs:
        from tqdm import tqdm

        ctx = mp.get_context("spawn")
        bar = tqdm(total=len(jobs) + len(records), initial=len(records), desc=label, unit="ep", file=sys.stderr,
                   mininterval=1.0 if sys.stderr.isatty() else 30.0, dynamic_ncols=True)
        with ctx.Pool(min(args.workers, len(jobs)), initializer=_init, initargs=(wargs,)) as pool, open(ep_path, "a") as f:
            for rec in pool.imap_unordered(_run, jobs):
                records.append(rec)
                f.write(json.dumps(rec, allow_nan=True) + "\n")
                f.flush()
                bar.update(1)
                if not args.quiet:
                    msg = rec.get("error") or (f"pdms {rec['pdms']:.3f} nc {rec['nc']:.1f} dac {rec['dac']:.0f} "
                                               f"ttc {rec['ttc']:.0f} ep {rec['ep']:.2f} c {rec['c']:.0f} {rec['end']}")
                    bar.write(f"{label} {rec['family']} s{rec['seed']}: {msg}", file=sys.stderr)
        bar.close()
    records.sort(key=lambda r: (fams.index(r["family"]), r["seed"]))
    with open(ep_path, "w") as f:
        for r in records:
            f.write(json.dumps(r, allow_nan=True) + "\n")
    summary = summarise(records)
    summary.update({"label": label, "planner": args.planner, "server": args.server, "model_info": info,
                    "skip_post_tuning": args.skip_post_tuning, "sampling": sampling or None,
                    "model_dir": args.model_dir, "episodes_per_family": args.episodes,
                    "seed_base": args.seed_base, "max_seconds": args.max_seconds, "workers": args.workers,
                    "wall_s": round(time.time() - t0, 1), "reference": str(ref_path) if reference else None,
                    "resumed_episodes": resumed, "tracker": sim.TRACKER, "server_env": server_env(args)})
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=True))
    return summary


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m dap_train.eval.closed_loop.harness", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--planner", default="dap", choices=list(PLANNERS))
    p.add_argument("--server", help="HOST:PORT of a running dap-server (planner dap)")
    p.add_argument("--model-dir", help="instead of --server: start dap-server with this model directory for the run")
    p.add_argument("--server-bin", help="the dap-server binary for --model-dir (default <repo>/target/release/dap-server)")
    p.add_argument("--precision", choices=["fp32", "int8"],
                   help="with --model-dir: the server's planner graph (default: the server's configuration, fp32)")
    p.add_argument("--label", help="row name and output folder (default: the planner's name)")
    p.add_argument("--model", help="model name sent with each request (empty: the server's default)")
    p.add_argument("--skip-post-tuning", action="store_true", help="send skip_post_tuning=true (ablation row)")
    p.add_argument("--num-samples", type=int, default=0, help="sampled candidates per plan (0/1: greedy, one plan)")
    p.add_argument("--temperature", type=float, default=0.0, help="sampling temperature (0: greedy)")
    p.add_argument("--action-decode", choices=["argmax", "expected"],
                   help="the greedy action rule each request asks for (default: the model's own, its manifest's)")
    p.add_argument("--top-k", type=int, default=0)
    p.add_argument("--top-p", type=float, default=0.0)
    p.add_argument("--episodes", type=int, default=8, help="episodes per family")
    p.add_argument("--families", help="comma-separated subset of " + ",".join(ALL_FAMILIES)
                   + f" (default {','.join(FAMILIES)}; racetrack, u_turn and exit need --profile v2)")
    p.add_argument("--profile", choices=PROFILES, default="v1",
                   help="the scenarios' traffic profile (data.scenarios): v1, or v2 with driver temperaments and "
                        "the racetrack, u_turn and exit (held-out) families")
    p.add_argument("--split", choices=list(SEED_BASES), default="test",
                   help="the seeds: val (31 000 000..) for choosing recipes, test (30 000 000..) for the card")
    p.add_argument("--seed-base", type=int, help="overrides --split")
    p.add_argument("--max-seconds", type=float, default=DEFAULT_MAX_SECONDS,
                   help="cap on the closed-loop time of an episode (s); the scenario's own limit applies too")
    p.add_argument("--workers", type=int, default=2, help="simulator processes (they share the one server)")
    p.add_argument("--reference", help="an expert run's episodes.jsonl for EP (default OUT/expert/episodes.jsonl)")
    p.add_argument("--out", default="../out/closed-loop")
    p.add_argument("--quiet", action="store_true", help="no line per episode (the progress bar stays)")
    p.add_argument("--resume", action="store_true", help="keep the episodes OUT/LABEL/episodes.jsonl already holds")
    add_connect_args(p)
    return p


def parse(argv=None):
    args = parser().parse_args(argv)
    if args.seed_base is None:
        args.seed_base = SEED_BASES[args.split]
    return args


def main(argv=None) -> None:
    args = parse(argv)
    s = run(args)
    o = s["overall"]
    fmt = lambda v: "nan" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.3f}"
    print(f"{s['label']}: {o['episodes']} episodes, PDMS {fmt(o['pdms'])} NC {fmt(o['nc'])} DAC {fmt(o['dac'])} "
          f"TTC {fmt(o['ttc'])} EP {fmt(o['ep'])} C {fmt(o['c'])} collisions {fmt(o['collision'])} "
          f"completed {fmt(o['completed'])} speed {fmt(o['mean_speed'])} m/s, errors {s['errors']}, {s['wall_s']} s")


if __name__ == "__main__":
    main()
