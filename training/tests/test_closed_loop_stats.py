"""Bootstrap intervals (dap_train.eval.closed_loop.stats), the tables built on them, and the model
card's closed-loop section regenerated from the committed records."""
import json
import shutil

import numpy as np
import pytest

from conftest import ROOT
from dap_train.eval.closed_loop import card, stats, table


def test_two_episode_sample_has_the_enumerated_interval():
    # Resampling {0, 1} gives means 0, 0.5, 1 with probabilities 1/4, 1/2, 1/4: the 2.5% and
    # 97.5% quantiles are 0 and 1.
    m, lo, hi = stats.interval([0.0, 1.0])
    assert (m, lo, hi) == (0.5, 0.0, 1.0)
    b = stats.bootstrap_means([0.0, 1.0])
    assert np.mean(b == 0.5) == pytest.approx(0.5, abs=0.02) and np.mean(b == 0.0) == pytest.approx(0.25, abs=0.02)


def test_binary_sample_matches_the_normal_approximation():
    v = np.array([0.0, 1.0] * 200)  # p = 0.5, n = 400: half width 1.96 · sqrt(0.25 / 400) = 0.049
    m, lo, hi = stats.interval(v)
    assert m == 0.5
    assert (hi - lo) / 2 == pytest.approx(0.049, abs=0.004)
    assert lo < 0.5 < hi


def test_stratified_resampling_keeps_each_family_whole():
    # Family a scores 0 every time, family b 1: every stratified resample has mean 0.5 exactly,
    # while an unstratified one spreads.
    v = [0.0] * 10 + [1.0] * 10
    fam = ["a"] * 10 + ["b"] * 10
    assert stats.interval(v, fam) == (0.5, 0.5, 0.5)
    _, lo, hi = stats.interval(v)
    assert hi - lo > 0.3


def test_paired_difference_cancels_what_the_episodes_share():
    rng = np.random.default_rng(1)
    scene = rng.uniform(0.0, 1.0, 60)  # how hard each episode is, shared by both planners
    a, b = scene, scene - 0.05
    m, lo, hi = stats.paired_interval(a, b)
    assert (m, lo, hi) == pytest.approx((0.05, 0.05, 0.05)) and stats.resolved(lo, hi)
    # Unpaired, the two intervals overlap: the difference could not be told.
    _, alo, ahi = stats.interval(a)
    _, blo, bhi = stats.interval(b)
    assert alo < bhi and blo < ahi
    assert not stats.resolved(-0.01, 0.02) and stats.resolved(-0.03, -0.001)
    with pytest.raises(ValueError, match="different sizes"):
        stats.paired_interval([1.0, 2.0], [1.0])


def toy_runs(n_per_family=6):
    fams = ["highway", "merge"]
    rng = np.random.default_rng(7)
    keys = [(f, 100 + i) for f in fams for i in range(n_per_family)]
    base = rng.uniform(0.2, 0.9, len(keys))
    other = rng.permutation(base)

    def recs(v, label):
        return [{"label": label, "family": f, "seed": s, "end": "time_limit", "pdms": float(x), "nc": 1.0, "dac": 1.0,
                 "ttc": 1.0, "ep": float(x), "c": 1.0, "collision": 0.0, "at_fault_collision": 0.0, "completed": 1.0,
                 "mean_speed": 10.0} for (f, s), x in zip(keys, v)]

    return {"a": recs(base, "a"), "a-minus": recs(base - 0.1, "a-minus"), "shuffled": recs(other, "shuffled")}


def test_tables_mark_only_the_resolved_differences():
    runs = toy_runs()
    keys = table.common_episodes(runs)
    diff = table.difference_table(runs, keys, ["a"])
    assert "| a-minus | **-0.100 [-0.100, -0.100]** |" in diff
    shuffled = next(line for line in diff.splitlines() if line.startswith("| shuffled |"))
    assert "**" not in shuffled and "+0.000" in shuffled  # the same scores in another order
    con = table.contrast_table(runs, keys, [("a vs a-minus", "a", "a-minus"), ("a vs shuffled", "a", "shuffled")])
    assert con.splitlines()[2].endswith("| PDMS, EP |") and con.splitlines()[3].endswith("| none |")
    # A row that misses an episode: the tables keep the episodes every row has.
    runs["a"] = runs["a"][1:]
    assert len(table.common_episodes(runs)) == len(keys) - 1


def test_the_table_command_writes_contrasts_and_refuses_unknown_rows(tmp_path, capsys):
    runs = toy_runs()
    for label, recs in runs.items():
        (tmp_path / f"{label}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    files = [str(tmp_path / f"{label}.jsonl") for label in runs]
    table.main(files + ["--contrast", "a:a-minus", "--out", str(tmp_path / "t.md")])
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if line.startswith("| a vs a-minus (a − a-minus) |"))
    assert "**+0.100 [+0.100, +0.100]**" in row and row.endswith("| PDMS, EP |")
    assert (tmp_path / "t.md").read_text() + "\n" == out
    for bad in (["--contrast", "a:nope"], ["--contrast", "a"]):
        with pytest.raises(SystemExit):
            table.main(files + bad)
        assert "--contrast" in capsys.readouterr().err


def test_plan_change_table_skips_rows_without_plans():
    runs = toy_runs()
    keys = table.common_episodes(runs)
    assert table.plan_change_table(runs, keys) is None  # no row records plan changes
    for i, r in enumerate(runs["a"]):
        # The first episode ended before its second plan; the others change by 1 or 3 m.
        r["plan_change_m"] = None if i == 0 else {"1s": 1.0 + 2 * (i % 2), "1s_lateral": 0.5, "2s": 2.0,
                                                    "2s_lateral": None}
    t = table.plan_change_table(runs, keys)
    row = next(line for line in t.splitlines() if line.startswith("| a |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == str(len(keys) - 1)
    m = np.mean([1.0 + 2 * (i % 2) for i in range(1, len(keys))])
    assert cells[2].startswith(f"{m:.2f} [") and cells[3] == "0.50 [0.50, 0.50]" and cells[5] == "–"
    assert "No plans recorded for: a-minus, shuffled." in t


@pytest.mark.parametrize("name", ["dap-small", "dap-v2"])
def test_model_card_section_is_what_the_committed_records_give(tmp_path, name):
    model = ROOT / "models" / name
    text = (model / "MODEL_CARD.md").read_text()
    sec = card.section(model)
    assert sec in text, f"run `python -m dap_train.eval.closed_loop.card ../models/{name}`"
    assert card.main([str(model), "--check"]) == 0
    spec = json.loads((model / "closed_loop" / "card.json").read_text())
    assert len(table.common_episodes({lb: table.load(model / "closed_loop" / f"{lb}.jsonl") for lb in spec["rows"]})) >= 100
    # One episode's score changed in a copy of the records: the check fails.
    copy = tmp_path / name
    copy.mkdir()
    shutil.copytree(model / "closed_loop", copy / "closed_loop")
    shutil.copyfile(model / "MODEL_CARD.md", copy / "MODEL_CARD.md")
    p = copy / "closed_loop" / f"{spec['rows'][0]}.jsonl"
    recs = [json.loads(x) for x in p.read_text().splitlines()]
    recs[0]["pdms"] = 1.0 - recs[0]["pdms"]
    p.write_text("".join(json.dumps(r) + "\n" for r in recs))
    assert card.main([str(copy), "--check"]) == 1
