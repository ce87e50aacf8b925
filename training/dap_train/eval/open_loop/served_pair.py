"""Two `dap-cli score` runs on the same scenes, compared scene by scene: the served planner under
two settings (fp32 against int8, one model against another).

    python -m dap_train.eval.open_loop.served_pair A_OUT B_OUT [--json FILE]

Reads A_OUT/scenes.csv and B_OUT/scenes.csv (docs/SCORING.md), pairs the rows by key and reports,
for L2 at 1–4 s, ADE, FDE and the collision and off-road flags: the two means, B − A with a 95%
interval from a bootstrap over whole episodes (metrics.paired_difference; a scene's episode is its
scene id less the `-tNNNN` time), and B / A − 1. A scene in only one run is an error: the pair
would not be on the same scenes.
"""
from __future__ import annotations

import argparse
import csv
import json
import re
import sys
from pathlib import Path

import numpy as np

from dap_train.eval.open_loop.metrics import paired_difference

COLUMNS = [("l2_1.0", "L2@1s"), ("l2_2.0", "L2@2s"), ("l2_3.0", "L2@3s"), ("l2_4.0", "L2@4s"), ("ade", "ADE"),
           ("fde", "FDE"), ("collision", "collision"), ("off_road", "off-road")]


class PairError(Exception):
    pass


def read_scores(out: Path) -> dict[str, dict]:
    path = out / "scenes.csv"
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    except OSError as e:
        raise PairError(f"{path}: {e.strerror or e}") from None
    need = {"key", "scene_id", "gt_collision", "gt_off_road"} | {c for c, _ in COLUMNS}
    if rows and not need <= set(rows[0]):
        raise PairError(f"{path}: lacks the columns {sorted(need - set(rows[0]))}")
    return {r["key"]: r for r in rows}


def _value(row: dict, col: str, path: Path) -> float:
    """The column as a number; a flag (0/1) is NaN where the ground truth itself has it (the
    report's exclusion: such a scene does not count in that rate)."""
    if col in ("collision", "off_road") and row.get(f"gt_{col}") == "1":
        return float("nan")
    v = row[col]
    if v in ("", "nan", "NaN"):
        return float("nan")
    try:
        return float(v)
    except ValueError:
        raise PairError(f"{path}: scene {row['key']}: {col} = {v!r} is not a number") from None


def episode(scene_id: str) -> str:
    return re.sub(r"-t\d+$", "", scene_id)


def compare(a_out: Path, b_out: Path) -> dict:
    a, b = read_scores(a_out), read_scores(b_out)
    if set(a) != set(b):
        only_a, only_b = sorted(set(a) - set(b)), sorted(set(b) - set(a))
        raise PairError(f"{a_out} and {b_out} scored different scenes: {len(only_a)} only in the first "
                        f"({only_a[:3]}), {len(only_b)} only in the second ({only_b[:3]})")
    if not a:
        raise PairError(f"{a_out / 'scenes.csv'}: no scenes")
    keys = sorted(a)
    groups = [episode(a[k]["scene_id"]) for k in keys]
    out = {"a": str(a_out), "b": str(b_out), "scenes": len(keys), "episodes": len(set(groups)), "metrics": {}}
    for col, _ in COLUMNS:
        va = np.array([_value(a[k], col, a_out / "scenes.csv") for k in keys])
        vb = np.array([_value(b[k], col, b_out / "scenes.csv") for k in keys])
        # A scene counts in both runs or in neither (the flags' exclusions follow the ground truth).
        both = ~(np.isnan(va) | np.isnan(vb))
        d = paired_difference(va[both], vb[both], np.asarray(groups)[both])
        d["ratio"] = (d["b"] / d["a"] - 1.0) if d["a"] else None
        d["equal_scenes"] = int((va[both] == vb[both]).sum())
        out["metrics"][col] = d
    return out


def table(r: dict) -> str:
    lines = [f"{r['scenes']} scenes from {r['episodes']} episodes; A = `{r['a']}`, B = `{r['b']}`; B − A with a "
             "95% interval from a bootstrap over episodes.", "",
             "| metric | A | B | B − A [95% interval] | B / A − 1 | scenes equal |", "| --- | --- | --- | --- | --- | --- |"]
    for col, name in COLUMNS:
        d = r["metrics"][col]
        if d["a"] is None:
            continue
        pct = col in ("collision", "off_road")
        s = 100.0 if pct else 1.0
        u = " pt" if pct else " m"
        lo, hi = d["ci95"]
        ratio = "–" if d["ratio"] is None else f"{100 * d['ratio']:+.2f}%"
        lines.append(f"| {name} | {s * d['a']:.3f}{'%' if pct else ' m'} | {s * d['b']:.3f}{'%' if pct else ' m'} | "
                     f"{s * d['diff']:+.4f}{u} [{s * lo:+.4f}, {s * hi:+.4f}] | {ratio} | {d['equal_scenes']} / {d['scenes']} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m dap_train.eval.open_loop.served_pair", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a", type=Path, help="the first `dap-cli score --out` folder")
    p.add_argument("b", type=Path, help="the second, on the same scenes")
    p.add_argument("--json", type=Path, help="also write the comparison here")
    args = p.parse_args(argv)
    try:
        r = compare(args.a, args.b)
    except PairError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(table(r))
    if args.json:
        args.json.write_text(json.dumps(r, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
