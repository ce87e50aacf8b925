"""The Rust scorer (`dap-cli score`) against the independent Python metrics: both run on the same
plans (the real server and CLI binaries from `cargo build --release`) and must agree to 1e-6."""
import csv
import json
import subprocess

import pytest

from conftest import ROOT
from dap_train.eval.closed_loop.planners import start_server
from dap_train.eval.open_loop import score_check

BIN = ROOT / "target" / "release"
SHARD = str(ROOT / "tests" / "fixtures" / "scenes" / "sample.dapscene")


@pytest.fixture(scope="module")
def server():
    for b in ("dap-server", "dap-cli"):
        assert (BIN / b).exists(), f"{BIN / b} is missing: run `cargo build --release` first (scripts/test.sh does)"
    p, addr = start_server(ROOT / "models" / "dap-fixture", BIN / "dap-server")
    try:
        yield f"http://{addr}"
    finally:
        p.kill()
        p.wait()


def test_python_metrics_match_the_rust_report(server, tmp_path):
    scenes = [SHARD, SHARD]
    r = subprocess.run([BIN / "dap-cli", "score", "--server", server, "--scenes", *scenes, "--concurrency", "2",
                        "--quiet", "--out", tmp_path], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    report = json.loads((tmp_path / "report.json").read_text())
    ours, per = score_check.recompute(str(tmp_path), scenes)
    assert ours["overall"]["scenes"] == 16 and len(per) == 16
    diffs = [d for k in ours for d in score_check.compare(ours[k], report[k], k)]
    assert not diffs, "\n".join(diffs)
    # Per scene: every column of scenes.csv.
    with open(tmp_path / "scenes.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 16
    for row in rows:
        m = per[row["key"]]
        for k, v in enumerate(m["l2"]):
            assert abs(float(row[f"l2_{(k + 1) * 0.5:.1f}"]) - v) <= 1e-6, (row["key"], k)
        for col in ("ade", "fde", "ahe", "fhe", "lon_accel_min", "lon_accel_max", "lat_accel_max", "lon_jerk_max",
                    "yaw_rate_max", "yaw_accel_max"):
            assert abs(float(row[col]) - m[col]) <= 1e-6, (row["key"], col, row[col], m[col])
        for col in ("collision", "gt_collision", "off_road", "gt_off_road"):
            assert (row[col] == "1") == m[col], (row["key"], col)


def test_the_model_card_reads_a_served_report(server, tmp_path):
    # The card's "served" row comes from a real report; a report on other scenes, or no report, is
    # refused naming the file.
    from dap_train.export import model_card

    r = subprocess.run([BIN / "dap-cli", "score", "--server", server, "--scenes", SHARD, "--quiet", "--out", tmp_path],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    path = tmp_path / "report.json"
    overall = json.loads(path.read_text())["overall"]
    card = {"eval_scenes": 8, "eval_split": "test", "action_decode": "expected"}
    m = model_card.served_metrics(path, card)
    assert m["scored"] == 8 and m["failed"] == 0
    assert m["l2_4s"] == overall["l2_4s"] and m["offroad_rate"] == overall["off_road_rate"]
    assert "| the model as served" in model_card.metrics_table({"served": m}, ["served"])
    text = model_card._gain_text("served", m["l2_4s"], 2 * m["l2_4s"])
    assert "a 50.0% reduction" in text and text.endswith("met)")
    assert model_card._gain_text("served", m["l2_4s"], 1.2 * m["l2_4s"]).endswith("not met)")
    with pytest.raises(SystemExit, match=r"report.json: 8 scenes scored, but the card's metrics are on 9"):
        model_card.served_metrics(path, dict(card, eval_scenes=9))
    with pytest.raises(SystemExit, match="the card's rows use the `expected` rule"):
        model_card.served_metrics(_with(path, tmp_path, action_decode="ACTION_DECODE_ARGMAX"), card)
    with pytest.raises(SystemExit, match="missing.json: not a readable dap-cli score report"):
        model_card.served_metrics(tmp_path / "missing.json", card)
    with pytest.raises(SystemExit, match=r"--served .*missing.json: no such file"):
        model_card.main([str(tmp_path), "--served", str(tmp_path / "missing.json")])


def _with(path, tmp_path, **changes):
    out = tmp_path / "changed.json"
    out.write_text(json.dumps({**json.loads(path.read_text()), **changes}))
    return out


def test_the_python_metrics_can_fail():
    # A box test and a polygon test that must give these answers, and a report that differs.
    assert score_check.boxes_overlap((0, 0, 0, 4, 2), (3.9, 0, 0, 4, 2))
    assert not score_check.boxes_overlap((0, 0, 0.7853981633974483, 4, 2), (2.6, -2.6, 2.356194490192345, 4, 2))
    assert score_check.inside((1, 1), [(0, 0), (2, 0), (2, 2), (0, 2)])
    assert score_check.compare({"a": 1.0}, {"a": 1.0 + 2e-6}, "x") == ["x.a: 1.0 vs 1.000002"]
