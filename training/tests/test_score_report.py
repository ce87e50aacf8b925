"""The Rust scorer (`dap-cli score`) against the independent Python metrics: both run on the same
plans (the real server and CLI binaries from `cargo build --release`) and must agree to 1e-6."""
import csv
import json
import subprocess

import pytest

from conftest import ROOT
from dap_eval.planners import start_server
from dap_train.eval import score_check as open_loop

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
    ours, per = open_loop.recompute(str(tmp_path), scenes)
    assert ours["overall"]["scenes"] == 16 and len(per) == 16
    diffs = [d for k in ours for d in open_loop.compare(ours[k], report[k], k)]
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


def test_the_python_metrics_can_fail():
    # A box test and a polygon test that must give these answers, and a report that differs.
    assert open_loop.boxes_overlap((0, 0, 0, 4, 2), (3.9, 0, 0, 4, 2))
    assert not open_loop.boxes_overlap((0, 0, 0.7853981633974483, 4, 2), (2.6, -2.6, 2.356194490192345, 4, 2))
    assert open_loop.inside((1, 1), [(0, 0), (2, 0), (2, 2), (0, 2)])
    assert open_loop.compare({"a": 1.0}, {"a": 1.0 + 2e-6}, "x") == ["x.a: 1.0 vs 1.000002"]
