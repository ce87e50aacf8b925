"""The rounds of several `bench/models_side_by_side.sh` runs of the same two servers, pooled: each
round's p50 ratio B / A (the two servers measured back to back, so that the machine's drift over a
run cancels), their median with a 95% bootstrap interval over rounds, and in how many rounds B was
the faster. Prints JSON.

    python bench/pool_rounds.py docs/perf/RECORD.json            # a record holding "runs"
    python bench/pool_rounds.py OUT1/summary.json OUT2/summary.json
"""
import argparse
import json
import random
import statistics
import sys


def runs_of(path: str) -> list[dict]:
    """The side-by-side summaries in `path`: one summary.json, or a record with a "runs" list."""
    with open(path) as f:
        d = json.load(f)
    runs = d["runs"] if "runs" in d else [d]
    for r in runs:
        if "p50_ms_by_round" not in r:
            raise SystemExit(f"{path}: a run without p50_ms_by_round (not a models_side_by_side.sh summary)")
    return runs


def pooled(runs: list[dict], resamples: int = 10_000, seed: int = 0) -> dict:
    models = {tuple(r["models"]) for r in runs}
    if len(models) != 1:
        raise SystemExit(f"the runs compare different models: {sorted(models)}")
    ratios, per_run = [], []
    for r in runs:
        a, b = r["p50_ms_by_round"]
        q = [y / x for x, y in zip(a, b)]
        ratios += q
        per_run.append({"rounds": len(q), "ratio_of_median_p50": statistics.median(b) / statistics.median(a),
                        "median_ratio_by_round": statistics.median(q)})
    rng = random.Random(seed)
    boot = sorted(statistics.median(rng.choices(ratios, k=len(ratios))) for _ in range(resamples))
    return {"models": list(models.pop()), "runs": per_run, "rounds": len(ratios),
            "median_ratio_b_over_a": statistics.median(ratios),
            "ci95": [boot[int(0.025 * resamples)], boot[int(0.975 * resamples) - 1]],
            "rounds_b_faster": sum(x < 1 for x in ratios)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("paths", nargs="+")
    a = ap.parse_args()
    json.dump(pooled([r for p in a.paths for r in runs_of(p)]), sys.stdout, indent=1)
    print()


if __name__ == "__main__":
    main()
