"""DAgger: the planner drives, the expert labels the states it visits."""
import json

import numpy as np
import pytest
import torch

from dap_train.config import ModelConfig
from dap_train.model.planner import Planner
from dap_train.model.vqvae import VQVAE
from dap_train.train import dagger
from dap_train.train.dagger import Relabeler, TorchPlanner, collect, round_jobs


def _tiny():
    # The data's layout (H 4, T 8, the 64 × 32 raster) on a tiny network.
    return ModelConfig(name="tiny", codebook_size=32, code_dim=8, vq_channels=(8, 8, 8), n_layers=1, n_heads=2,
                       d_model=32, n_experts=2, expert_top_k=1, d_expert=32, ego_features=("speed",))


def test_the_states_the_planner_visits_are_labelled_by_the_expert(monkeypatch):
    torch.manual_seed(0)
    cfg = _tiny()
    planner = TorchPlanner(cfg, VQVAE(cfg).eval(), Planner(cfg).eval())
    kept = []
    real = Relabeler.__init__

    def spy(self, *a, **k):
        real(self, *a, **k)
        kept.append(self)

    monkeypatch.setattr(Relabeler, "__init__", spy)
    samples, stats = collect(cfg, planner, [("highway", 42)], "train", every=1, profile="v2", log=lambda m: None,
                               max_seconds=5.0)
    assert stats["episodes"][0]["samples"] == len(samples) >= 2
    rl = kept[0]
    H, T = cfg.history_steps, cfg.horizon_steps
    by_t = {round(f.t, 3): f for f in rl.frames}
    differs = 0
    for s in samples:
        assert s.split == "train" and "dagger" in s.scene_id and s.family == "highway"
        assert s.history.shape == (H, 5) and s.future.shape == (T, 5) and s.bev_future.shape[0] == T
        # The history is what the planner drove: the frames logged along the rollout.
        t0 = s.t0_s
        assert round(t0, 3) in by_t
        assert np.allclose(s.history[-1, 3], by_t[round(t0, 3)].ego[3], atol=1e-4)
        # The future is the expert's from there, not what the untrained planner did next.
        nxt = [by_t.get(round(t0 + (k + 1) * cfg.dt_s, 3)) for k in range(T)]
        if all(f is not None for f in nxt):
            driven = np.array([f.ego[3] for f in nxt])
            differs += not np.allclose(driven, s.future[:, 3], atol=0.05)
    assert differs >= 1


def test_rounds_use_disjoint_seeds_outside_the_logged_data():
    a, b = round_jobs("train", ["highway", "merge"], 4, 0), round_jobs("train", ["highway", "merge"], 4, 1)
    assert not {s for _, s in a} & {s for _, s in b}
    assert min(s for _, s in a) >= 1_000_000 and [f for f, _ in a] == ["highway", "merge", "highway", "merge"]


def test_a_stopped_collection_continues_from_its_finished_episodes(tmp_path, monkeypatch):
    torch.manual_seed(0)
    cfg = _tiny()
    planner = TorchPlanner(cfg, VQVAE(cfg).eval(), Planner(cfg).eval())
    parts = tmp_path / "parts"
    parts.mkdir()
    jobs = [("highway", 42)]
    first, st1 = collect(cfg, planner, jobs, "train", every=1, log=lambda m: None, max_seconds=4.0, parts=parts)
    assert len(first) >= 1 and (parts / "highway-42.json").exists()

    def no_driving(*a, **k):
        raise AssertionError("a finished episode was driven again")

    monkeypatch.setattr(dagger, "run_episode", no_driving)
    again, st2 = collect(cfg, planner, jobs, "train", every=1, log=lambda m: None, max_seconds=4.0, parts=parts)
    # Compared as JSON: an episode's PDMS may be NaN, which equals nothing.
    assert json.dumps(st2) == json.dumps(st1) and [s.scene_id for s in again] == [s.scene_id for s in first]
    assert all(np.array_equal(a.future, b.future) and np.array_equal(a.bev, b.bev) for a, b in zip(first, again))
    # The folder is keyed by the model and the settings: another model's episodes are refused.
    model = tmp_path / "m"
    model.mkdir()
    (model / "checkpoint.pt").write_bytes(b"one")
    dagger.parts_folder(tmp_path / "out", model, "train", "v2", 2)
    dagger.parts_folder(tmp_path / "out", model, "train", "v2", 2)
    (model / "checkpoint.pt").write_bytes(b"two")
    with pytest.raises(SystemExit, match="another model or other settings"):
        dagger.parts_folder(tmp_path / "out", model, "train", "v2", 2)


def test_workers_give_the_collection_one_process_gives(tmp_path, monkeypatch):
    torch.manual_seed(0)
    cfg = _tiny()
    planner = TorchPlanner(cfg, VQVAE(cfg).eval(), Planner(cfg).eval())
    jobs = [("highway", 42), ("merge", 43), ("highway", 44)]
    one, two = tmp_path / "one", tmp_path / "two"
    one.mkdir()
    two.mkdir()
    serial, st1 = collect(cfg, planner, jobs, "train", every=1, log=lambda m: None, max_seconds=3.0, parts=one)
    dagger.drive_in_workers(cfg, planner, jobs, "train", 1, "v2", two, workers=2, max_seconds=3.0)
    assert sorted(p.name for p in two.glob("*.json")) == sorted(p.name for p in one.glob("*.json"))

    def no_driving(*a, **k):
        raise AssertionError("an episode the workers finished was driven again")

    monkeypatch.setattr(dagger, "run_episode", no_driving)
    merged, st2 = collect(cfg, planner, jobs, "train", every=1, log=lambda m: None, max_seconds=3.0, parts=two)
    assert len(serial) >= 3 and [s.scene_id for s in merged] == [s.scene_id for s in serial]
    assert all(np.array_equal(a.future, b.future) and np.array_equal(a.bev, b.bev) for a, b in zip(serial, merged))
    assert [e["samples"] for e in st2["episodes"]] == [e["samples"] for e in st1["episodes"]]


@pytest.mark.parametrize("flag", ["--episodes", "--every", "--workers"])
def test_a_count_below_one_is_refused_naming_the_flag(tmp_path, flag):
    with pytest.raises(SystemExit, match=f"{flag}: expected a count of at least 1, got 0"):
        dagger.main(["--model", str(tmp_path / "model"), "--out", str(tmp_path / "out"), flag, "0"])
    assert not (tmp_path / "out").exists()


class _Fixed(dagger.Planner):
    """A planner whose every plan says who made it (its speed)."""

    def __init__(self, speed: float):
        self.speed, self.begun = speed, []

    def begin(self, episode_id: str) -> None:
        self.begun.append(episode_id)

    def plan(self, obs):
        t = np.arange(1, 9) * 0.5
        return dagger.Plan(t=t, xyyaw=np.zeros((8, 3)), speed=np.full(8, self.speed))


def _whose(mixed, episode_id: str, n: int = 400) -> list[float]:
    mixed.begin(episode_id)
    return [float(mixed.plan(None).speed[0]) for _ in range(n)]


def test_the_mixture_takes_the_experts_plan_with_probability_beta():
    learner, expert = _Fixed(1.0), _Fixed(2.0)
    assert set(_whose(dagger.MixedPlanner(learner, expert, 0.0), "a")) == {1.0}
    assert set(_whose(dagger.MixedPlanner(learner, expert, 1.0), "a")) == {2.0}
    mixed = dagger.MixedPlanner(learner, expert, 0.3)
    drawn = _whose(mixed, "highway-cl-s1")
    share = drawn.count(2.0) / len(drawn)
    assert 0.22 < share < 0.38
    assert mixed.counts["expert"] == drawn.count(2.0) and mixed.counts["learner"] == drawn.count(1.0)
    # The draws are the episode's: the same episode is driven the same way, another differently.
    assert _whose(mixed, "highway-cl-s1") == drawn and _whose(mixed, "highway-cl-s2") != drawn
    assert learner.begun[-1] == expert.begun[-1] == "highway-cl-s2"
    with pytest.raises(ValueError, match="beta"):
        dagger.MixedPlanner(learner, expert, 1.5)


def test_a_mixed_collection_counts_whose_plans_drove(monkeypatch):
    torch.manual_seed(0)
    cfg = _tiny()
    from dap_train.eval.closed_loop.planners import TrackedExpert

    mixed = dagger.MixedPlanner(TorchPlanner(cfg, VQVAE(cfg).eval(), Planner(cfg).eval()), TrackedExpert(), 0.5)
    samples, stats = collect(cfg, mixed, [("highway", 42)], "train", every=1, profile="v2", log=lambda m: None,
                             max_seconds=4.0)
    ep = stats["episodes"][0]
    assert ep["expert_plans"] >= 1 and ep["learner_plans"] >= 1 and ep["samples"] == len(samples) >= 1
    json.dumps(ep, allow_nan=False)  # null, not NaN, where the episode's PDMS is undefined


def test_the_served_planner_drives_the_collection_through_dap_server(tmp_path):
    """--served: the states come from dap-server's plans (with its post-tuning and guards), one
    PlanStream session per episode, in the forked workers too."""
    from dap_train.eval.closed_loop.planners import ROOT, start_server
    from dap_train.train.run_files import load_model

    model = ROOT / "models" / "dap-fixture"
    cfg, _, _ = load_model(model)
    proc, addr = start_server(str(model))
    try:
        planner = dagger.ServedPlanner(addr)
        jobs = [("highway", 42), ("merge", 43)]
        parts = tmp_path / "parts"
        parts.mkdir()
        dagger.drive_in_workers(cfg, planner, jobs, "train", 1, "v2", parts, workers=2, max_seconds=3.0)
        assert planner.plans == 0, "the parent drove episodes the workers were given"
        samples, stats = collect(cfg, planner, jobs, "train", every=1, log=lambda m: None, max_seconds=3.0,
                                 parts=parts)
        assert len(samples) >= 2 and [e["seed"] for e in stats["episodes"]] == [42, 43]
        # One episode driven again in this process goes through the server: one plan per replan.
        again, st = collect(cfg, planner, [("highway", 44)], "train", every=1, log=lambda m: None, max_seconds=3.0)
        assert planner.plans >= 4 and st["episodes"][0]["samples"] == len(again) >= 1
        planner.close()
    finally:
        proc.terminate()
        proc.wait(timeout=60)


def test_the_served_collections_key_names_only_the_server_configuration(monkeypatch):
    from dap_train.eval.closed_loop.planners import config_overrides

    monkeypatch.setenv("DAP_POST_TUNE__LEAD_GUARD", "false")
    monkeypatch.setenv("DAP_VENV", "/x")
    assert config_overrides().get("DAP_POST_TUNE__LEAD_GUARD") == "false"
    assert "DAP_VENV" not in config_overrides()
