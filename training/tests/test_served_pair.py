"""served_pair: two dap-cli score runs compared scene by scene."""
import csv

import pytest

from dap_train.eval.open_loop import served_pair

HEADER = (["key", "scene_id", "family", "command", "latency_s"] + [f"l2_{0.5 * k:.1f}" for k in range(1, 9)]
          + ["ade", "fde", "ahe", "fhe", "collision", "gt_collision", "off_road", "gt_off_road"]
          + ["lon_accel_min", "lon_accel_max", "lat_accel_max", "lon_jerk_max", "yaw_rate_max", "yaw_accel_max"])


def _write(out, rows):
    out.mkdir()
    with open(out / "scenes.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        for key, sid, l2_4, coll, gt_coll in rows:
            w.writerow([key, sid, "highway", 0, 0.01] + [l2_4 / 8 * k for k in range(1, 9)]
                       + [l2_4 / 2, l2_4, 0, 0, coll, gt_coll, 0, 0] + [0] * 6)


def test_the_pair_differences_by_scene_and_excludes_what_the_ground_truth_excludes(tmp_path):
    sids = [f"highway-test-s{e}-t{t:04d}" for e in range(4) for t in (10, 20)]
    a = [(f"x#{i}", s, 2.0, 0, 0) for i, s in enumerate(sids)]
    # B: 0.5 m worse on every scene; collides in scene 0 and in scene 1, whose ground truth collides.
    b = [(k, s, l2 + 0.5, int(i in (0, 1)), int(i == 1)) for i, (k, s, l2, _, _) in enumerate(a)]
    a[1] = (a[1][0], a[1][1], 2.0, 0, 1)
    _write(tmp_path / "a", a)
    _write(tmp_path / "b", b)
    r = served_pair.compare(tmp_path / "a", tmp_path / "b")
    assert r["scenes"] == 8 and r["episodes"] == 4
    l2 = r["metrics"]["l2_4.0"]
    assert l2["a"] == pytest.approx(2.0) and l2["diff"] == pytest.approx(0.5) and l2["ci95"] == pytest.approx([0.5, 0.5])
    assert l2["ratio"] == pytest.approx(0.25) and l2["equal_scenes"] == 0
    c = r["metrics"]["collision"]
    assert c["scenes"] == 7 and c["b"] == pytest.approx(1 / 7) and c["only_b"] == 1
    assert "| L2@4s | 2.000 m | 2.500 m | +0.5000 m" in served_pair.table(r)


def test_runs_on_different_scenes_are_refused(tmp_path):
    _write(tmp_path / "a", [("x#0", "highway-test-s0-t0010", 1.0, 0, 0), ("x#1", "highway-test-s0-t0020", 1.0, 0, 0)])
    _write(tmp_path / "b", [("x#0", "highway-test-s0-t0010", 1.0, 0, 0)])
    with pytest.raises(served_pair.PairError, match="different scenes: 1 only in the first"):
        served_pair.compare(tmp_path / "a", tmp_path / "b")
    assert served_pair.main([str(tmp_path / "a"), str(tmp_path / "missing")]) == 2
