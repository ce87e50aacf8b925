"""bench/pool_rounds.py: the rounds of several side-by-side runs pooled into one ratio."""
import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
_spec = importlib.util.spec_from_file_location("pool_rounds", ROOT / "bench" / "pool_rounds.py")
pool_rounds = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pool_rounds)


def _run(a, b, models=("A", "B")):
    return {"models": list(models), "p50_ms_by_round": [a, b]}


def test_rounds_are_paired_within_their_run_and_pooled(tmp_path):
    # Run 1 on a fast machine, run 2 on a slow one: the per-round ratios are 0.5 and 2.0 in both.
    runs = [_run([10, 10, 10], [5, 5, 20]), _run([40, 40], [20, 80])]
    p = pool_rounds.pooled(runs, resamples=500)
    assert p["rounds"] == 5 and p["rounds_b_faster"] == 3
    assert p["median_ratio_b_over_a"] == 0.5
    assert [r["median_ratio_by_round"] for r in p["runs"]] == [0.5, 1.25]
    lo, hi = p["ci95"]
    assert 0.5 <= lo <= hi <= 2.0
    # A record with "runs" and a bare summary read the same way.
    (tmp_path / "rec.json").write_text(json.dumps({"runs": runs}))
    (tmp_path / "one.json").write_text(json.dumps(runs[0]))
    assert pool_rounds.runs_of(str(tmp_path / "rec.json")) == runs
    assert pool_rounds.runs_of(str(tmp_path / "one.json")) == [runs[0]]


def test_runs_of_different_models_or_not_summaries_are_refused(tmp_path):
    with pytest.raises(SystemExit, match="different models"):
        pool_rounds.pooled([_run([1], [1]), _run([1], [1], models=("A", "C"))])
    (tmp_path / "x.json").write_text(json.dumps({"runs": [{"models": ["A", "B"]}]}))
    with pytest.raises(SystemExit, match="p50_ms_by_round"):
        pool_rounds.runs_of(str(tmp_path / "x.json"))


def test_the_committed_engine_record_pools_to_its_documented_ratio():
    rec = ROOT / "docs/perf/2026-12-25-batch1-engine-before-v2-dap-small-vs-dap-v2.json"
    p = pool_rounds.pooled(pool_rounds.runs_of(str(rec)))
    assert p["rounds"] == 29 and p["rounds_b_faster"] == 17
    assert round(p["median_ratio_b_over_a"], 2) == 0.97
    assert [round(x, 2) for x in p["ci95"]] == [0.90, 1.03]
