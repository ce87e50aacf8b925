"""Closed loop end to end: highway-env drives the real dap-server (release binary, fixture model)
over PlanStream for a few short episodes, and a scripted planner that drives into a car scores
NC = 0."""
import json
import math

import numpy as np
import pytest

from conftest import ROOT
from dap_train.config import RasterSpec
from dap_train.eval.closed_loop import harness, table
from dap_train.eval.closed_loop.planners import ConstantVelocity, DapServer, Rammer, start_server
from dap_train.eval.closed_loop.sim import run_episode

FINITE = ("pdms", "nc", "dac", "ttc", "ep", "c", "progress_m", "mean_speed", "collision", "completed")


@pytest.fixture(scope="module")
def server(server_bin):
    p, addr = start_server(ROOT / "models" / "dap-fixture", server_bin)
    try:
        yield addr
    finally:
        p.kill()
        p.wait()


def test_closed_loop_runner_on_the_fixture_model(server, server_bin, tmp_path):
    """Two simulator processes share one server (the runner starts its own with --model-dir); a
    killed run resumes with the episodes it had not finished."""
    argv = ["--planner", "dap", "--model-dir", str(ROOT / "models" / "dap-fixture"), "--server-bin", str(server_bin),
            "--label", "dap-fixture", "--episodes", "1", "--max-seconds", "3", "--workers", "2", "--out", str(tmp_path),
            "--quiet"]
    summary = harness.run(harness.parse(argv))
    path = tmp_path / "dap-fixture" / "episodes.jsonl"
    assert summary["errors"] == 0, path.read_text()
    recs = [json.loads(x) for x in path.read_text().splitlines()]
    assert sorted(r["family"] for r in recs) == ["highway", "intersection", "merge", "roundabout"]
    for r in recs:
        for k in FINITE:
            assert math.isfinite(r[k]), (r["family"], k, r[k])
        assert 0.0 <= r["pdms"] <= 1.0 and r["reference_progress_m"] is not None
        assert r["plans"] >= 1 and r["plan_latency_ms"] > 0
    for k in FINITE:
        assert math.isfinite(summary["overall"][k]), k
    assert summary["model_info"]["name"] == "dap-fixture" and summary["model_dir"].endswith("dap-fixture")
    md = table.table({"dap-fixture": recs})
    rows = [line for line in md.splitlines() if line.startswith("| dap-fixture |")]
    assert len(rows) == 4, md  # the scores, the rates, PDMS per family, plan consistency
    assert rows[0].startswith("| dap-fixture | 4 |") and rows[0].count(" [") == 6  # six scores, each with its interval
    assert rows[2].count(" [") == 4  # one PDMS per family

    # Killed after two episodes, the last line cut short: --resume runs the other two only.
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:2]) + "\n" + lines[2][:17])
    again = harness.run(harness.parse(argv + ["--resume"]))
    assert again["overall"]["episodes"] == 4 and again["errors"] == 0
    resumed = [json.loads(x) for x in path.read_text().splitlines()]
    assert [r["family"] for r in resumed] == [r["family"] for r in recs]
    assert [r["wall_s"] for r in resumed[:2]] == [r["wall_s"] for r in recs[:2]]  # kept, not re-run
    # A resume of a different run is refused.
    with pytest.raises(SystemExit, match="different run"):
        harness.run(harness.parse(argv + ["--resume", "--max-seconds", "4"]))


@pytest.mark.parametrize("planner", ["expert-tracked", "lane-cv"])
def test_the_tracked_baselines_drive(planner):
    """The expert's own plan and constant speed along the lane, tracked: one short episode each."""
    from dap_train.eval.closed_loop.planners import make_planner

    rec = run_episode(make_planner(planner), "roundabout", 30_000_002, RasterSpec(), max_seconds=3.0,
                      reference_progress_m=30.0)
    assert rec["end"] != "error" and rec["plans"] == 6 and rec["progress_m"] > 5.0, rec
    assert math.isfinite(rec["pdms"]) and rec["comfort"]["windows"] >= 1


def test_sampled_candidates_run_in_closed_loop(server):
    p = DapServer(server, label="k4", num_samples=4, temperature=1.0)
    try:
        rec = run_episode(p, "merge", 30_000_001, RasterSpec(), max_seconds=1.0, reference_progress_m=30.0)
    finally:
        p.close()
    assert rec["plans"] == 2 and math.isfinite(rec["pdms"])


def test_the_action_rule_a_row_asks_for_reaches_the_server(server):
    """The fixture model's own rule is argmax: asking for it changes nothing, asking for the
    expected-value rule changes the plans of the same episode."""
    def plans(**kw):
        p = DapServer(server, label="rule", **kw)
        seen = []
        orig = p.plan
        p.plan = lambda obs: seen.append(orig(obs)) or seen[-1]
        try:
            run_episode(p, "highway", 30_000_002, RasterSpec(), max_seconds=1.5)
        finally:
            p.close()
        return np.stack([q.xyyaw for q in seen])

    own, argmax, expected = plans(), plans(action_decode="argmax"), plans(action_decode="expected")
    assert own.shape == argmax.shape == expected.shape and len(own) >= 3
    assert np.array_equal(own, argmax)
    assert np.abs(own - expected).max() > 1e-3
    with pytest.raises(ValueError, match="action_decode 'mode': expected argmax or expected"):
        DapServer(server, label="rule", action_decode="mode")


def test_stream_plans_are_in_the_ego_frame(server):
    """On the highway the fixture model plans forward at about the current speed."""
    p = DapServer(server, label="dap-fixture")
    seen = []
    orig = p.plan

    def spy(obs):
        r = orig(obs)
        seen.append((float(obs.ego_history[-1, 3]), r))
        return r

    p.plan = spy
    try:
        rec = run_episode(p, "highway", 30_000_001, RasterSpec(), max_seconds=2.0)
    finally:
        p.close()
    assert rec["plans"] == len(seen) >= 4
    for v, plan in seen:
        assert plan.xyyaw.shape == (8, 3)
        assert plan.t[0] == pytest.approx(0.5) and plan.t[-1] == pytest.approx(4.0)
        assert 0.5 * v * 0.5 < plan.xyyaw[0, 0] < 2.0 * v * 0.5 + 1.0
        assert abs(plan.xyyaw[0, 1]) < 1.0


def test_a_planner_that_drives_into_a_car_scores_nc_zero():
    rec = run_episode(Rammer(), "highway", 30_000_002, RasterSpec(), max_seconds=8.0, reference_progress_m=100.0)
    assert rec["end"] == "collision" and rec["collision"] == 1.0
    assert rec["collision_detail"]["at_fault"] and rec["collision_detail"]["other"] == "vehicle"
    assert rec["nc"] == 0.0 and rec["pdms"] == 0.0


def test_constant_velocity_on_a_straight_highway_keeps_its_lane():
    rec = run_episode(ConstantVelocity(), "highway", 30_000_000, RasterSpec(), max_seconds=4.0,
                      reference_progress_m=None)
    assert rec["dac"] == 1.0 and rec["end"] == "time_limit"
    assert rec["progress_m"] > 3.5 * rec["mean_speed"] * 0.9
    assert math.isnan(rec["ep"])  # no reference: EP (and PDMS) undefined, not guessed
    # Tracked, a straight constant-velocity plan is carried on by the next one.
    pc = rec["plan_change_m"]
    assert set(pc) == {"1s", "1s_lateral", "2s", "2s_lateral"} and 0.0 <= pc["1s_lateral"] <= pc["1s"] < 0.5, pc


def test_episodes_are_a_function_of_their_seed():
    a, b = (run_episode(ConstantVelocity(), "merge", 30_000_003, RasterSpec(), max_seconds=3.0, reference_progress_m=50.0)
            for _ in range(2))
    for r in (a, b):
        r.pop("wall_s"), r.pop("plan_latency_ms")
    assert a == b


def test_render_writes_a_strip(server, tmp_path):
    pytest.importorskip("matplotlib")
    from PIL import Image

    from dap_train.eval.closed_loop.render import render_episode

    d = render_episode(server, "highway", 30_000_000, tmp_path, ticks=3)
    rec = json.loads((d / "episode.json").read_text())
    assert rec["plans"] == 3 and rec["family"] == "highway"
    img = np.asarray(Image.open(d / "strip.png").convert("RGB"))
    # Three columns of panels, wider than tall per row; the plan's green is drawn.
    assert img.shape[1] > 300 and img.shape[0] > 200
    green = (img[..., 1] > 200) & (img[..., 0] < 120) & (img[..., 2] < 160)
    assert green.sum() > 20


def test_compare_runs_its_rows_on_the_profile_and_families_it_is_given(tmp_path, capsys):
    """compare passes --profile and --families to every row and records both in runs.json."""
    from dap_train.eval.closed_loop import compare

    rec = tmp_path / "records"
    compare.main(["--only", "constant-velocity", "--episodes", "1", "--families", "exit", "--profile", "v2",
                  "--max-seconds", "2", "--workers", "1", "--out", str(tmp_path / "out"), "--records", str(rec)])
    runs = json.loads((rec / "runs.json").read_text())
    assert set(runs) == {"constant-velocity"}
    assert runs["constant-velocity"]["profile"] == "v2" and runs["constant-velocity"]["families"] == "exit"
    eps = [json.loads(x) for x in (rec / "constant-velocity.jsonl").read_text().splitlines()]
    assert [e["family"] for e in eps] == ["exit"]
    assert json.loads((tmp_path / "out" / "constant-velocity" / "run.json").read_text())["profile"] == "v2"
    assert "constant-velocity" in capsys.readouterr().out


def test_compare_runs_a_models_int8_planner_beside_its_fp32_one(tmp_path, server_bin):
    """--int8-of LABEL adds LABEL-int8, a row on the server started with precision = "int8"; the server's
    ModelInfo (kept in runs.json) says which planner graph drove."""
    from dap_train.eval.closed_loop import compare

    labels = [r[r.index("--label") + 1] for r in compare.rows([("m", "d"), ("n", "e")], True, None, 0, 1.0, {"m"})
              if "--label" in r]
    assert labels == ["m", "m-int8", "n"]
    rec = tmp_path / "records"
    compare.main(["--model", f"fx={ROOT / 'models' / 'dap-fixture'}", "--int8-of", "fx", "--no-ablation", "--only", "fx-int8",
                  "--episodes", "1", "--families", "highway", "--max-seconds", "2", "--workers", "1",
                  "--server-bin", str(server_bin), "--out", str(tmp_path / "out"), "--records", str(rec)])
    runs = json.loads((rec / "runs.json").read_text())
    assert set(runs) == {"fx-int8"}
    assert runs["fx-int8"]["precision"] == "int8" and runs["fx-int8"]["model_info"]["precision"] == "int8"
