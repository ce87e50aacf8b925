"""Simulator data: the rasterizer, the highway-env episodes, the splits and the scene shards."""
import json

import numpy as np
import pytest

from dap_train.config import ModelConfig, RasterSpec
from dap_train.data.raster import MapLayers, pixel_grid, render_layers

SPEC = RasterSpec()
C = {n: i for i, n in enumerate(SPEC.channels)}


def _pixels(mask: np.ndarray) -> set[tuple[int, int]]:
    return {(int(r), int(c)) for r, c in zip(*np.nonzero(mask))}


def _world(ego, x, y):
    """Ego-frame point → world, for an ego at world pose `ego`."""
    c, s = np.cos(ego[2]), np.sin(ego[2])
    return ego[0] + c * x - s * y, ego[1] + s * x + c * y


EMPTY = MapLayers([], [], [])


@pytest.mark.parametrize("ego", [(0.0, 0.0, 0.0), (103.0, -47.0, 0.7), (-5.0, 12.0, -2.9)])
def test_vehicle_box_lands_on_expected_pixels(ego):
    # Pixel (r, c) has its centre at x = (56 − r)·2, y = (16 − c)·2 in the ego frame.
    # A 5 × 2 m box at (20, 4) covers the centres x ∈ {18, 20, 22}, y = 4: rows 45–47, column 14.
    # A box along y (yaw π/2) at (10, −6) covers x = 10, y ∈ {−4, −6, −8}: row 51, columns 18–20.
    boxes = []
    for x, y, yaw in ((20.0, 4.0, 0.0), (10.0, -6.0, np.pi / 2)):
        wx, wy = _world(ego, x, y)
        boxes.append((wx, wy, ego[2] + yaw, 5.0, 2.0))
    out = render_layers(SPEC, ego, EMPTY, np.array(boxes), (5.0, 2.0))
    assert _pixels(out[C["vehicles"]]) == {(45, 14), (46, 14), (47, 14), (51, 18), (51, 19), (51, 20)}
    assert _pixels(out[C["ego"]]) == {(55, 16), (56, 16), (57, 16)}
    assert not out[C["drivable"]].any() and not out[C["lane_centerline"]].any()
    assert set(np.unique(out)) <= {0, 255}


def test_lane_lands_on_expected_pixels():
    # A 4 m lane along x at y = −6 (columns: y = −6 → 19), its side lines at y = −4 and −8.
    ego = (30.0, 8.0, 0.4)
    line = lambda y: np.array([_world(ego, x, y) for x in (-60.0, 300.0)])
    out = render_layers(SPEC, ego, MapLayers([line(-6.0)], [4.0], [line(-4.0), line(-8.0)]), np.zeros((0, 5)), (5.0, 2.0))
    rows = set(range(SPEC.height))
    assert _pixels(out[C["lane_centerline"]]) == {(r, 19) for r in rows}
    assert _pixels(out[C["lane_divider"]]) == {(r, c) for r in rows for c in (18, 20)}
    assert _pixels(out[C["drivable"]]) == {(r, c) for r in rows for c in (18, 19, 20)}


def test_lane_end_is_square():
    # A lane that ends at x = 20 (mid-pixel row 46): drivable up to row 46, not beyond.
    out = render_layers(SPEC, (0.0, 0.0, 0.0), MapLayers([np.array([[-40.0, 0.0], [20.0, 0.0]])], [4.0], []),
                        np.zeros((0, 5)), (5.0, 2.0))
    assert {r for r, _ in _pixels(out[C["drivable"]])} == set(range(46, 64))


def _brute(ego, centres, widths, lines):
    gx, gy = pixel_grid(SPEC)
    wx, wy = _world(ego, gx.ravel(), gy.ravel())
    p = np.stack([wx, wy], 1)
    drv, cen, div = (np.zeros(len(p), bool) for _ in range(3))

    def segments(line):
        for a, b in zip(line[:-1], line[1:]):
            d = b - a
            ll = d @ d
            w = p - a
            t = (w @ d) / ll
            perp = np.abs(w[:, 0] * d[1] - w[:, 1] * d[0]) / np.sqrt(ll)
            yield t, perp, np.hypot(*(w - np.clip(t, 0, 1)[:, None] * d).T)

    for line, wd in zip(centres, widths):
        for t, perp, dist in segments(line):
            drv |= (t >= 0) & (t <= 1) & (perp <= wd / 2)
            cen |= dist <= 1.0
        for v in line[1:-1]:
            drv |= np.hypot(*(p - v).T) <= wd / 2
    for line in lines:
        for _, _, dist in segments(line):
            div |= dist <= 1.0
    return [m.reshape(SPEC.height, SPEC.width) for m in (drv, cen, div)]


def test_render_layers_equals_full_grid_evaluation():
    # The renderer only tests pixels near each segment piece; it must agree with testing all.
    rng = np.random.default_rng(0)
    for _ in range(25):
        centres, widths, lines = [], [], []
        for _ in range(int(rng.integers(1, 5))):
            if rng.uniform() < 0.4:
                p = np.stack([rng.uniform(-200, 200, 2), rng.uniform(-100, 100, 2)], 1)
            else:
                ph = rng.uniform(0, 6.3) + np.linspace(0, rng.uniform(0.3, 4), int(rng.integers(3, 30)))
                p = rng.uniform(-60, 60, 2) + rng.uniform(8, 60) * np.stack([np.cos(ph), np.sin(ph)], 1)
            centres.append(p)
            widths.append(float(rng.uniform(3, 5)))
            lines.append(p + rng.uniform(-3, 3, 2))
        ego = (float(rng.uniform(-20, 20)), float(rng.uniform(-20, 20)), float(rng.uniform(-3.1, 3.1)))
        out = render_layers(SPEC, ego, MapLayers(centres, widths, lines), np.zeros((0, 5)), (5.0, 2.0))
        for name, ref in zip(("drivable", "lane_centerline", "lane_divider"), _brute(ego, centres, widths, lines)):
            assert np.array_equal(out[C[name]] > 0, ref), name


# ------------------------------------------------------------------------------ episodes

CFG = ModelConfig()
FAMILY_SEEDS = {"highway": 0, "merge": 1, "intersection": 0, "roundabout": 0}


@pytest.fixture(scope="module")
def episodes():
    from dap_train.data.episode import run_episode

    return {f: run_episode(CFG, f, s) for f, s in FAMILY_SEEDS.items()}


@pytest.fixture(scope="module")
def samples(episodes):
    from dap_train.data.episode import samples_from_episode

    return {f: samples_from_episode(CFG, ep, "train") for f, ep in episodes.items()}


def test_timing_is_2hz(episodes):
    from dap_train.data.scenarios import LOG_HZ, SIM_HZ

    assert SIM_HZ % LOG_HZ == 0 and LOG_HZ == 2 and 1.0 / LOG_HZ == CFG.dt_s
    for ep in episodes.values():
        t = np.array([f.t for f in ep.frames])
        assert np.allclose(np.diff(t), 0.5)
        # The logged speed matches the distance covered between frames (the poses really are 0.5 s apart).
        xy = np.stack([f.ego[:2] for f in ep.frames])
        v = np.array([f.ego[3] for f in ep.frames])
        step = np.hypot(*np.diff(xy, axis=0).T) / 0.5
        assert np.median(np.abs(step - 0.5 * (v[1:] + v[:-1]))) < 0.3


def test_sample_shapes_and_frames(samples):
    H, T, r = CFG.history_steps, CFG.horizon_steps, CFG.raster
    for family, ss in samples.items():
        assert len(ss) >= 5, family
        for s in ss:
            assert s.family == family and s.split == "train"
            assert s.bev.shape == (H, r.num_channels, r.height, r.width) and s.bev.dtype == np.uint8
            assert s.bev_future.shape == (T, r.num_channels, r.height, r.width)
            assert s.history.shape == (H, 5) and s.future.shape == (T, 5)
            assert np.all(s.history[-1, :3] == 0.0)
            assert np.allclose(s.history_times, [-1.5, -1.0, -0.5, 0.0])
            assert np.allclose(s.future_times, np.arange(1, 9) * 0.5)
            assert s.command in (1, 2, 3)
            n = len(s.agent_ids)
            assert s.agents.shape == (H + T, n, 6) and s.agent_valid.shape == (H + T, n)
            assert np.array_equal(s.agent_valid, ~np.isnan(s.agents[..., 0]))
            assert s.lanes and all(np.hypot(*ln.centre.T).max() <= 150.0 + 1e-3 for ln in s.lanes)
            assert (s.bev[:, C["ego"]] > 0).any(axis=(1, 2)).all()
            assert np.all(np.abs(s.history[:, 2]) <= np.pi) and np.all(s.history[:, 3] >= 0)


def test_stored_geometry_reproduces_the_current_raster(samples):
    # bev[-1] is rendered in the ego frame at t = 0, where the stored lanes and boxes live.
    for ss in samples.values():
        s = ss[len(ss) // 2]
        k = CFG.history_steps - 1
        boxes = s.agents[k][s.agent_valid[k]][:, :5].astype(np.float64)
        lay = MapLayers([ln.centre for ln in s.lanes], [ln.width for ln in s.lanes],
                        [ln.left for ln in s.lanes if ln.left_type != "none"] +
                        [ln.right for ln in s.lanes if ln.right_type != "none"])
        out = render_layers(CFG.raster, (0.0, 0.0, 0.0), lay, boxes, (s.ego_length, s.ego_width))
        for name in ("drivable", "lane_centerline", "lane_divider", "vehicles", "ego"):
            agree = np.mean((out[C[name]] > 0) == (s.bev[k, C[name]] > 0))
            assert agree > 0.995, (s.scene_id, name, agree)


def test_intersection_commands_follow_the_route():
    from dap_train.data.episode import generate_episode

    cmds = set()
    for seed in range(3):
        for s in generate_episode(CFG, "intersection", seed, "train"):
            cmds.add(s.command)
            # A turn command means the route turns that way: the future ends on that side.
            if s.command in (1, 3) and abs(s.future[-1, 1]) > 3.0:
                assert np.sign(s.future[-1, 1]) == (1 if s.command == 1 else -1), s.scene_id
    assert {1, 3} <= cmds and 2 in cmds


def test_episodes_are_reproducible_from_seeds():
    from dap_train.data.episode import generate_episode
    from dap_train.data.scene_format import encode

    a = [encode(s) for s in generate_episode(CFG, "merge", 7, "val")]
    b = [encode(s) for s in generate_episode(CFG, "merge", 7, "val")]
    c = [encode(s) for s in generate_episode(CFG, "merge", 8, "val")]
    assert a == b and a != c


def test_splits_draw_from_disjoint_seeds():
    from dap_train.data.generate import SEEDS_PER_SPLIT, episode_plan

    seeds = {sp: {episode_plan(sp, e)[1] for e in (0, 1, 2, SEEDS_PER_SPLIT - 1)} for sp in ("train", "val", "test")}
    assert not (seeds["train"] & seeds["val"]) and not (seeds["train"] & seeds["test"]) and not (seeds["val"] & seeds["test"])
    ranges = sorted((min(v), max(v)) for v in seeds.values())
    assert all(a[1] < b[0] for a, b in zip(ranges, ranges[1:]))
    with pytest.raises(ValueError):
        episode_plan("train", SEEDS_PER_SPLIT)


# ------------------------------------------------------------------------------ shards


def _same(a, b):
    assert a.scene_id == b.scene_id and a.command == b.command and a.family == b.family
    for f in ("bev", "bev_future", "agent_ids", "agent_valid", "history", "future"):
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    assert np.array_equal(a.agents, b.agents, equal_nan=True)
    assert [ln.id for ln in a.lanes] == [ln.id for ln in b.lanes]
    for la, lb in zip(a.lanes, b.lanes):
        assert np.array_equal(la.centre, lb.centre) and np.array_equal(la.right, lb.right)
        assert (la.left_type, la.right_type, la.width) == (lb.left_type, lb.right_type, lb.width)


def test_shard_round_trip_and_bad_files(samples, tmp_path):
    from dap_train.data.scene_format import SceneFormatError, SceneWriter, read_scene, read_scenes

    written = [ss[0] for ss in samples.values()] + [samples["roundabout"][-1]]
    path = tmp_path / "x.dapscene"
    with SceneWriter(path) as w:
        for s in written:
            w.write(s)
    back = list(read_scenes(path))
    assert len(back) == len(written)
    for a, b in zip(written, back):
        _same(a, b)
    _same(read_scene(path, 2), written[2])
    data = path.read_bytes()
    bad = tmp_path / "bad.dapscene"
    bad.write_bytes(data[:-100])
    with pytest.raises(SceneFormatError, match=r"bad\.dapscene: record 4"):
        list(read_scenes(bad))
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0x40
    bad.write_bytes(bytes(flipped))
    with pytest.raises(SceneFormatError, match="checksum"):
        list(read_scenes(bad))
    bad.write_bytes(b"NOTSCENE" + data[8:])
    with pytest.raises(SceneFormatError, match="not a scene shard"):
        list(read_scenes(bad))


def test_generate_command_writes_a_split(tmp_path):
    from dap_train.data.generate import SPLIT_SEEDS, SEEDS_PER_SPLIT, main
    from dap_train.data.scene_format import read_scenes, shard_paths

    main(["--out", str(tmp_path), "--split", "val", "--samples", "7", "--workers", "1", "--shard-size", "4",
          "--families", "intersection", "--quiet"])
    paths = shard_paths(tmp_path, "val")
    assert [p.name for p in paths] == ["val-00000.dapscene", "val-00001.dapscene"]
    got = [s for p in paths for s in read_scenes(p)]
    assert len(got) == 7 and all(s.split == "val" and s.family == "intersection" for s in got)
    assert all(SPLIT_SEEDS["val"] <= s.seed < SPLIT_SEEDS["val"] + SEEDS_PER_SPLIT for s in got)
    summary = json.loads((tmp_path / "val.json").read_text())
    assert summary["samples"] == 7 and summary["shards"] == [p.name for p in paths]
    assert not list(tmp_path.glob("*.part"))


def test_an_interrupted_generation_resumes_to_the_same_bytes(tmp_path, monkeypatch):
    """A run stopped after its first shard, resumed, writes the shards an uninterrupted run writes;
    a resume with other settings starts over."""
    from dap_train.data import generate as G

    args = dict(split="val", samples=9, workers=1, shard_size=4, families=("u_turn", "racetrack"), progress=False,
                profile="v2")
    whole = tmp_path / "whole"
    G.generate(whole, **args)
    real = G.SceneWriter

    class Stop(Exception):
        pass

    class StopAfterOneShard(real):
        made = 0

        def __init__(self, path):
            StopAfterOneShard.made += 1
            if StopAfterOneShard.made == 2:
                raise Stop  # the second shard never starts
            super().__init__(path)

    cut = tmp_path / "cut"
    monkeypatch.setattr(G, "SceneWriter", StopAfterOneShard)
    with pytest.raises(Stop):
        G.generate(cut, **args)
    monkeypatch.setattr(G, "SceneWriter", real)
    prog = json.loads((cut / "val.progress.json").read_text())
    assert prog["shards"] == ["val-00000.dapscene"] and prog["written"] == 4
    (cut / "val-00001.dapscene").write_bytes(b"partial")  # what a stopped run may leave
    (cut / "val-00002.dapscene.part").write_bytes(b"partial")  # what a killed SceneWriter leaves
    G.generate(cut, **args, resume=True)
    names = sorted(p.name for p in whole.glob("val-*.dapscene"))
    assert names == sorted(p.name for p in cut.glob("val-*.dapscene")) and len(names) == 3
    for n in names:
        assert (whole / n).read_bytes() == (cut / n).read_bytes(), n
    assert not list(cut.glob("*.part"))
    # Other settings: the old shards are not kept.
    G.generate(cut, **{**args, "samples": 5}, resume=True)
    assert sorted(p.name for p in cut.glob("val-*.dapscene")) == ["val-00000.dapscene", "val-00001.dapscene"]


def test_a_finished_split_grows_with_resume_to_what_one_run_writes(tmp_path):
    """--resume with a larger --samples keeps the shards written and goes on from where they end:
    the same shards as one run when the earlier count filled whole shards, and the same scenes in
    the same order otherwise; a smaller count than was written starts over."""
    from dap_train.data import generate as G
    from dap_train.data.scene_format import read_scenes, shard_paths

    args = dict(split="val", workers=1, shard_size=4, families=("u_turn", "racetrack"), progress=False, profile="v2")
    whole = tmp_path / "whole"
    G.generate(whole, samples=9, **args)
    grown = tmp_path / "grown"
    G.generate(grown, samples=4, **args)
    first = (grown / "val-00000.dapscene").read_bytes()
    summary = G.generate(grown, samples=9, resume=True, **args)
    assert (grown / "val-00000.dapscene").read_bytes() == first
    names = sorted(p.name for p in whole.glob("val-*.dapscene"))
    assert names == sorted(p.name for p in grown.glob("val-*.dapscene"))
    for n in names:
        assert (whole / n).read_bytes() == (grown / n).read_bytes(), n
    assert summary["samples"] == 9 and json.loads((grown / "val.json").read_text())["samples"] == 9

    def scenes(d):
        return [(s.scene_id, s.seed, s.t0_s) for p in shard_paths(d, "val") for s in read_scenes(p)]

    odd = tmp_path / "odd"
    G.generate(odd, samples=5, **args)
    G.generate(odd, samples=9, resume=True, **args)
    assert scenes(odd) == scenes(whole) and len(scenes(whole)) == 9
    G.generate(odd, samples=3, resume=True, **args)  # fewer than were written: a new split
    assert scenes(odd) == scenes(whole)[:3] and len(shard_paths(odd, "val")) == 1


@pytest.mark.parametrize("family", ["racetrack", "u_turn", "exit"])
def test_v2_families_drive_their_route(family):
    """The v2 layouts give scenes on the road, with the episode's drawn traffic temperament; the v1
    profile refuses them."""
    from dap_train.data.episode import generate_episode
    from dap_train.data.scenarios import DRIVERS, make_episode

    got = generate_episode(CFG, family, 3, "val", profile="v2")
    assert len(got) >= 5
    assert all(s.family == family and s.source["drivers"] in DRIVERS for s in got)
    moved = max(float(np.hypot(*(s.future[-1, :2]))) for s in got)
    assert moved > 5.0
    with pytest.raises(ValueError, match="v2 traffic profile"):
        make_episode(family, 3)


def test_v1_profile_is_unchanged_by_the_v2_draws():
    """The v2 draws use their own random stream: v1 episodes are those dap-small was trained on."""
    from dap_train.data.episode import generate_episode

    v1 = generate_episode(CFG, "highway", 11, "val")
    v2 = generate_episode(CFG, "highway", 11, "val", profile="v2")
    assert "drivers" not in v1[0].source and "drivers" in v2[0].source


def test_samples_feed_the_training_batch(samples):
    from dap_train.model.vqvae import VQVAE
    from dap_train.train.bc import SequenceBatch

    ss = [ss[0] for ss in samples.values()]
    sb = SequenceBatch(CFG, VQVAE(CFG), [s.to_scene() for s in ss], [s.future_xyyv() for s in ss])
    assert len(sb) == len(ss)
