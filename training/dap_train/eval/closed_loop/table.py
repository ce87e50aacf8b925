"""Markdown tables of closed-loop results with 95% bootstrap intervals (stats.py): one row per
planner/model label, on the (family, seed) episodes every row has.

    python -m dap_train.eval.closed_loop.table ../out/closed-loop/*/episodes.jsonl [--out table.md] \\
        [--baseline expert --baseline dap-small-bc]

Each argument is an episodes.jsonl (or a folder holding one, or a <label>.jsonl of committed
records). Only the (family, seed) pairs present in every file are scored, so that every row and
every paired difference is on the same episodes.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from dap_train.data.scenarios import ALL_FAMILIES as FAMILIES
from dap_train.eval.closed_loop import metrics as M
from dap_train.eval.closed_loop import stats

SCORES = [("PDMS", "pdms"), ("NC", "nc"), ("DAC", "dac"), ("TTC", "ttc"), ("EP", "ep"), ("C", "c")]
RATES = [("collision rate", "collision"), ("at-fault rate", "at_fault_collision"), ("route completion", "completed"),
         ("mean speed (m/s)", "mean_speed")]
# The scores a contrast compares.
CONTRAST_KEYS = [("PDMS", "pdms"), ("NC", "nc"), ("DAC", "dac"), ("TTC", "ttc"), ("EP", "ep"), ("C", "c"),
                 ("collision rate", "collision")]


def load(path: Path) -> list[dict]:
    p = path / "episodes.jsonl" if path.is_dir() else path
    return [json.loads(line) for line in p.read_text().splitlines() if line.strip()]


def label_of(recs: list[dict], path: Path) -> str:
    return next((r.get("label") or r.get("planner") for r in recs), path.stem)


def common_episodes(runs: dict[str, list[dict]]) -> list[tuple[str, int]]:
    """The (family, seed) pairs every run finished without an error, families in their order."""
    keys = None
    for recs in runs.values():
        k = {(r["family"], int(r["seed"])) for r in recs if r.get("end") != "error"}
        keys = k if keys is None else keys & k
    order = {f: i for i, f in enumerate(FAMILIES)}
    return sorted(keys or set(), key=lambda fs: (order.get(fs[0], len(order)), fs[1]))


def column(recs: list[dict], keys: list, key: str) -> np.ndarray:
    by = {(r["family"], int(r["seed"])): r for r in recs}
    return np.array([float(by[k][key]) for k in keys], np.float64)


def _num(v: float, key: str, signed: bool = False) -> str:
    if v is None or not math.isfinite(v):
        return "–"
    f = "{:+.1f}" if key == "mean_speed" and signed else "{:.1f}" if key == "mean_speed" else "{:+.3f}" if signed else "{:.3f}"
    return f.format(v)


def cell(m: float, lo: float, hi: float, key: str, signed: bool = False) -> str:
    return f"{_num(m, key, signed)} [{_num(lo, key, signed)}, {_num(hi, key, signed)}]"


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _head(names: list[str]) -> list[str]:
    return [_row(names), _row(["---"] + ["---:"] * (len(names) - 1))]


def scores_table(runs: dict[str, list[dict]], keys: list, columns=SCORES) -> str:
    """The scores (or, with RATES, the rates) per planner: mean [95% interval] over the episodes,
    stratified by family."""
    fams = [k[0] for k in keys]
    out = _head(["planner", "episodes"] + [c for c, _ in columns])
    for label, recs in runs.items():
        cells = [label, str(len(keys))]
        for _, k in columns:
            cells.append(cell(*stats.interval(column(recs, keys, k), fams), k))
        out.append(_row(cells))
    return "\n".join(out) + "\n"


# (header, key of the records' plan_change_m) for each horizon of metrics.plan_change: the
# distance, then its part across the earlier plan's direction.
PLAN_CHANGE = [col for i, h in enumerate(M.PLAN_CHANGE_HORIZONS_S)
               for col in ((f"plan change @{h:g} s (m)" if i == 0 else f"@{h:g} s", f"{h:g}s"),
                           (f"lateral @{h:g} s", f"{h:g}s_lateral"))]


def plan_change_table(runs: dict[str, list[dict]], keys: list) -> str | None:
    """Plan consistency per planner (metrics.plan_change): mean [95% interval] over the episodes
    with at least two plans, stratified by family; rows without the records' `plan_change_m`
    (the native expert, which makes no plans, and rows recorded before the field) are named
    below the table. None when no row has it."""
    out, without = _head(["planner", "episodes"] + [c for c, _ in PLAN_CHANGE]), []
    for label, recs in runs.items():
        by = {(r["family"], int(r["seed"])): r.get("plan_change_m") for r in recs}
        ks = [k for k in keys if by.get(k)]
        if not ks:
            without.append(label)
            continue
        cells = [label, str(len(ks))]
        for _, c in PLAN_CHANGE:
            v = [(k[0], by[k][c]) for k in ks if by[k].get(c) is not None]
            if not v:
                cells.append("–")
                continue
            m, lo, hi = stats.interval(np.array([x for _, x in v], np.float64), [f for f, _ in v])
            cells.append(f"{m:.2f} [{lo:.2f}, {hi:.2f}]")
        out.append(_row(cells))
    if len(without) == len(runs):
        return None
    note = f"\nNo plans recorded for: {', '.join(without)}.\n" if without else ""
    return "\n".join(out) + "\n" + note


def family_table(runs: dict[str, list[dict]], keys: list) -> str:
    """PDMS per family per planner: mean [95% interval] over that family's episodes."""
    fams = [f for f in FAMILIES if any(k[0] == f for k in keys)]
    out = _head(["planner"] + [f"PDMS {f}" for f in fams])
    for label, recs in runs.items():
        cells = [label]
        for f in fams:
            fk = [k for k in keys if k[0] == f]
            cells.append(cell(*stats.interval(column(recs, fk, "pdms")), "pdms"))
        out.append(_row(cells))
    return "\n".join(out) + "\n"


def family_intervals(runs: dict[str, list[dict]], keys: list) -> dict:
    """{label: {family or "overall": (mean, low, high)}} of PDMS (for the figure)."""
    out: dict = {}
    fams = [f for f in FAMILIES if any(k[0] == f for k in keys)]
    for label, recs in runs.items():
        out[label] = {f: stats.interval(column(recs, [k for k in keys if k[0] == f], "pdms")) for f in fams}
        out[label]["overall"] = stats.interval(column(recs, keys, "pdms"), [k[0] for k in keys])
    return out


def difference_table(runs: dict[str, list[dict]], keys: list, baselines: list[str]) -> str:
    """PDMS of every planner less each baseline's, paired by episode: mean [95% interval], bold
    where the interval excludes 0 (the difference is resolved)."""
    fams = [k[0] for k in keys]
    bases = [b for b in baselines if b in runs]
    out = _head(["planner"] + [f"ΔPDMS vs {b}" for b in bases])
    for label, recs in runs.items():
        cells = [label]
        for b in bases:
            if b == label:
                cells.append("–")
                continue
            m, lo, hi = stats.paired_interval(column(recs, keys, "pdms"), column(runs[b], keys, "pdms"), fams)
            c = cell(m, lo, hi, "pdms", signed=True)
            cells.append(f"**{c}**" if stats.resolved(lo, hi) else c)
        out.append(_row(cells))
    return "\n".join(out) + "\n"


def contrast_table(runs: dict[str, list[dict]], keys: list, contrasts: list[tuple[str, str, str]]) -> str:
    """Named contrasts A − B, paired by episode, on every score: mean [95% interval], bold where
    resolved, and the list of the resolved scores."""
    fams = [k[0] for k in keys]
    out = _head(["contrast (A − B)"] + [f"Δ{c}" for c, _ in CONTRAST_KEYS] + ["resolved"])
    for name, a, b in contrasts:
        if a not in runs or b not in runs:
            continue
        cells, res = [f"{name} ({a} − {b})"], []
        for c, k in CONTRAST_KEYS:
            m, lo, hi = stats.paired_interval(column(runs[a], keys, k), column(runs[b], keys, k), fams)
            s = cell(m, lo, hi, k, signed=True)
            if stats.resolved(lo, hi):
                res.append(c)
                s = f"**{s}**"
            cells.append(s)
        cells.append(", ".join(res) if res else "none")
        out.append(_row(cells))
    return "\n".join(out) + "\n"


def table(runs: dict[str, list[dict]], baselines: list[str] | None = None,
          contrasts: list[tuple[str, str, str]] | None = None) -> str:
    keys = common_episodes(runs)
    parts = [scores_table(runs, keys), scores_table(runs, keys, RATES), family_table(runs, keys)]
    pc = plan_change_table(runs, keys)
    if pc is not None:
        parts.append(pc)
    if baselines:
        parts.append(difference_table(runs, keys, baselines))
    if contrasts:
        missing = [x for _, a, b in contrasts for x in (a, b) if x not in runs]
        if missing:
            raise ValueError(f"--contrast names rows the results lack: {', '.join(missing)} (rows: {', '.join(runs)})")
        parts.append(contrast_table(runs, keys, contrasts))
    n = {f: sum(1 for k in keys if k[0] == f) for f in FAMILIES if any(k[0] == f for k in keys)}
    note = (f"{len(keys)} episodes common to every row ({', '.join(f'{v} {f}' for f, v in n.items())}); "
            f"95% intervals from a {stats.N_BOOT:,}-resample bootstrap over episodes, stratified by family.\n")
    return "\n".join(parts) + "\n" + note


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m dap_train.eval.closed_loop.table", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("results", nargs="+", help="episodes.jsonl files or the folders holding them")
    p.add_argument("--baseline", action="append", default=[], help="a label to difference every row against (paired)")
    p.add_argument("--contrast", action="append", default=[], metavar="A:B",
                   help="a paired contrast A − B on every score, with its resolved scores (repeatable)")
    p.add_argument("--out", help="also write the table to this file")
    a = p.parse_args(argv)
    contrasts = []
    for c in a.contrast:
        if c.count(":") != 1 or not all(c.split(":")):
            p.error(f"--contrast {c!r}: expected A:B, two row labels")
        x, y = c.split(":")
        contrasts.append((f"{x} vs {y}", x, y))
    runs: dict[str, list[dict]] = {}
    for path in a.results:
        recs = load(Path(path))
        runs[label_of(recs, Path(path))] = recs
    try:
        md = table(runs, a.baseline, contrasts)
    except ValueError as e:
        p.error(str(e))
    print(md)
    if a.out:
        Path(a.out).write_text(md)


if __name__ == "__main__":
    main()
