"""The whole comparison in one command, every row on the same seeds: the IDM/MOBIL expert
driving natively (EP's reference), the expert's own plan tracked, constant velocity, constant
speed along the lane, and per model directory DAP with post-tuning (and, unless --no-ablation,
without it; with --num-samples K, with K sampled candidates ranked by the server).

    python -m dap_train.eval.closed_loop.compare --model dap-small-bc=../models/dap-small \\
        --model dap-small-sac-bc=../models/dap-small/ablations/sac_bc --episodes 25 \\
        --out ../out/closed-loop --records ../models/dap-small/closed_loop [--resume]

Each model gets a dap-server of its own (<repo>/target/release/dap-server, or --server-bin) for
its rows. With --records DIR every finished row's episodes are copied to DIR/<label>.jsonl and
DIR/runs.json says how each row was run; `python -m dap_train.eval.closed_loop.card` makes the
model card's table and figures from them. --resume keeps the episodes a killed run finished.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import time
from pathlib import Path

from dap_train.eval.closed_loop import harness, table


def rows(models: list[tuple[str, str]], no_ablation: bool, no_post_tuning_of: set | None, num_samples: int,
         temperature: float, int8_of: set | None = None) -> list[list[str]]:
    out = [["--planner", "expert"], ["--planner", "expert-tracked"], ["--planner", "cv"], ["--planner", "lane-cv"]]
    for label, d in models:
        base = ["--planner", "dap", "--model-dir", d]
        out.append(base + ["--label", label])
        if not no_ablation and (no_post_tuning_of is None or label in no_post_tuning_of):
            out.append(base + ["--label", f"{label}-no-post-tuning", "--skip-post-tuning"])
        if int8_of and label in int8_of:
            out.append(base + ["--label", f"{label}-int8", "--precision", "int8"])
        if num_samples > 1:
            out.append(base + ["--label", f"{label}-k{num_samples}-t{temperature:g}",
                               "--num-samples", str(num_samples), "--temperature", str(temperature)])
    return out


def cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def source_commit() -> str | None:
    """The checkout's commit, with "-dirty" when tracked files differ from it; None outside git."""
    root = Path(__file__).resolve().parents[4]
    try:
        head = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=root, capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return head + ("-dirty" if dirty else "")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m dap_train.eval.closed_loop.compare", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", action="append", default=[], metavar="LABEL=DIR",
                   help="a model directory and its row label (repeatable)")
    p.add_argument("--episodes", type=int, default=25, help="episodes per family (every row runs the same seeds)")
    p.add_argument("--split", choices=list(harness.SEED_BASES), default="test",
                   help="val seeds for choosing recipes, test seeds for the card")
    p.add_argument("--max-seconds", type=float, default=harness.DEFAULT_MAX_SECONDS)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--families")
    p.add_argument("--profile", choices=harness.PROFILES, default="v1",
                   help="the scenarios' traffic profile of every row (harness --profile)")
    p.add_argument("--num-samples", type=int, default=0, help="also a sampled row per model with K candidates")
    p.add_argument("--temperature", type=float, default=1.0, help="temperature of the sampled rows")
    p.add_argument("--int8-of", help="comma-separated model labels that also get a row on their int8 planner "
                   "(LABEL-int8; the manifest must list planner_int8)")
    p.add_argument("--no-ablation", action="store_true", help="skip the no-post-tuning rows")
    p.add_argument("--no-post-tuning-of", help="comma-separated labels whose no-post-tuning row runs (default: every model's)")
    p.add_argument("--only", help="comma-separated row labels to run (the others are skipped)")
    p.add_argument("--server-bin")
    p.add_argument("--out", default="../out/closed-loop")
    p.add_argument("--records", help="copy each finished row's episodes to DIR/<label>.jsonl")
    p.add_argument("--resume", action="store_true", help="keep the episodes of a killed run")
    a = p.parse_args(argv)

    models = []
    for m in a.model:
        label, _, d = m.partition("=")
        if not label or not d:
            raise SystemExit(f"--model {m!r}: expected LABEL=DIR")
        if not (Path(d) / "manifest.json").exists():
            raise SystemExit(f"--model {m!r}: {d}/manifest.json does not exist")
        models.append((label, d))
    common = ["--episodes", str(a.episodes), "--split", a.split, "--max-seconds", str(a.max_seconds),
              "--workers", str(a.workers), "--out", a.out, "--quiet", "--profile", a.profile]
    common += ["--families", a.families] if a.families else []
    common += ["--server-bin", a.server_bin] if a.server_bin else []
    common += ["--resume"] if a.resume else []
    only = set(a.only.split(",")) if a.only else None
    npt = set(a.no_post_tuning_of.split(",")) if a.no_post_tuning_of else None
    records = Path(a.records) if a.records else None
    runs_path = records / "runs.json" if records else None
    runs_log = json.loads(runs_path.read_text()) if runs_path and runs_path.exists() else {}
    commit = source_commit()  # before the rows' records change the checkout
    labels = []
    for r in rows(models, a.no_ablation, npt, a.num_samples, a.temperature,
                  set(a.int8_of.split(",")) if a.int8_of else None):
        args = harness.parse(r + common)
        label = harness.row_label(args)
        if only is not None and label not in only:
            continue
        s = harness.run(args)
        labels.append(s["label"])
        o = s["overall"]
        print(f"{s['label']}: PDMS {o['pdms']:.3f} over {o['episodes']} episodes ({s['wall_s']} s)", flush=True)
        if records:
            records.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(Path(a.out) / s["label"] / "episodes.jsonl", records / f"{s['label']}.jsonl")
            prev = runs_log.get(s["label"], {})
            runs_log[s["label"]] = {
                "args": r, "planner": args.planner, "model_dir": args.model_dir, "skip_post_tuning": args.skip_post_tuning,
                "precision": (args.precision or "fp32") if args.planner == "dap" else None,
                "model_info": s["model_info"], "episodes_per_family": a.episodes, "split": a.split,
                "profile": a.profile, "families": args.families,
                "seed_base": args.seed_base, "max_seconds": a.max_seconds, "workers": a.workers,
                # A row that resumed episodes adds the wall time of its earlier part.
                "wall_s": round(s["wall_s"] + (prev.get("wall_s", 0.0) if s.get("resumed_episodes") else 0.0), 1),
                "errors": s["errors"], "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "tracker": s["tracker"], "commit": commit, "server_env": s.get("server_env"),
                "machine": {"cpus": os.cpu_count(), "cpu": platform.processor() or platform.machine(),
                            "cpu_flags": cpu_flags()},
            }
            runs_path.write_text(json.dumps(runs_log, indent=2, sort_keys=True) + "\n")
    runs_by_label = {lb: table.load(Path(a.out) / lb) for lb in labels}
    md = table.table(runs_by_label)
    (Path(a.out) / "table.md").write_text(md)
    print(md)


if __name__ == "__main__":
    main()
