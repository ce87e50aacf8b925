"""Markdown comparison table from saved closed-loop results: one row per planner/model label.

    python -m dap_train.eval.closed_loop.table ../out/closed-loop/*/episodes.jsonl [--out table.md] [--all-seeds]

Each argument is an episodes.jsonl (or a folder holding one). By default only the (family,
seed) pairs present in every file are scored, so that every row is on the same episodes.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from dap_train.data.scenarios import FAMILIES
from dap_train.eval.closed_loop import metrics as M

COLUMNS = [("PDMS", "pdms"), ("NC", "nc"), ("DAC", "dac"), ("TTC", "ttc"), ("EP", "ep"), ("C", "c"),
           ("collision rate", "collision"), ("at-fault rate", "at_fault_collision"),
           ("route completion", "completed"), ("mean speed (m/s)", "mean_speed")]


def load(path: Path) -> list[dict]:
    p = path / "episodes.jsonl" if path.is_dir() else path
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]


def _fmt(v: float, key: str) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "–"
    return f"{v:.1f}" if key == "mean_speed" else f"{v:.3f}"


def table(runs: dict[str, list[dict]], common: bool = True) -> str:
    keys = None
    if common:
        for recs in runs.values():
            k = {(r["family"], r["seed"]) for r in recs if r.get("end") != "error"}
            keys = k if keys is None else keys & k
    rows = []
    fams_present = [f for f in FAMILIES if any(r["family"] == f for recs in runs.values() for r in recs)]
    head = ["planner", "episodes"] + [c for c, _ in COLUMNS] + [f"PDMS {f}" for f in fams_present]
    rows.append("| " + " | ".join(head) + " |")
    rows.append("| " + " | ".join(["---"] + ["---:"] * (len(head) - 1)) + " |")
    for label, recs in runs.items():
        ok = [r for r in recs if r.get("end") != "error" and (keys is None or (r["family"], r["seed"]) in keys)]
        agg = M.aggregate(ok)
        per = [M.aggregate([r for r in ok if r["family"] == f])["pdms"] for f in fams_present]
        cells = [label, str(agg["episodes"])] + [_fmt(agg[k], k) for _, k in COLUMNS] + [_fmt(v, "pdms") for v in per]
        rows.append("| " + " | ".join(cells) + " |")
    note = ""
    if common and keys is not None:
        note = f"\n{len(keys)} episodes common to every row (family × seed).\n"
    return "\n".join(rows) + "\n" + note


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m dap_train.eval.closed_loop.table", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("results", nargs="+", help="episodes.jsonl files or the folders holding them")
    p.add_argument("--all-seeds", action="store_true", help="score every episode of each file, not only the common ones")
    p.add_argument("--out", help="also write the table to this file")
    a = p.parse_args(argv)
    runs: dict[str, list[dict]] = {}
    for path in a.results:
        recs = load(Path(path))
        label = next((r.get("label") or r.get("planner") for r in recs), Path(path).parent.name)
        runs[label] = recs
    md = table(runs, common=not a.all_seeds)
    print(md)
    if a.out:
        Path(a.out).write_text(md)


if __name__ == "__main__":
    main()
