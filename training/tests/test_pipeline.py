"""The tiny preset end to end on freshly simulated scenes (a few of each family)."""
import json

import numpy as np
import pytest
import torch

from dap_train.config import ModelConfig
from dap_train.data.episode import generate_episode
from dap_train.data.scenarios import FAMILIES
from dap_train.data.scene_format import SceneWriter


def _write_split(path, split, seed0, per_family):
    cfg = ModelConfig()
    n = 0
    with SceneWriter(path / f"{split}-00000.dapscene") as w:
        for i, fam in enumerate(FAMILIES):
            for s in generate_episode(cfg, fam, seed0 + i, split, stride=2)[:per_family]:
                w.write(s)
                n += 1
    return n


def test_tiny_pipeline_end_to_end(tmp_path, capsys):
    from dap_train.train.pipeline import main
    from dap_train.train.run_files import load_model

    data = tmp_path / "data"
    data.mkdir()
    assert _write_split(data, "train", 0, 3) >= 8
    assert _write_split(data, "test", 20_000_000, 1) >= 3
    out = tmp_path / "models" / "dap-tiny"
    main(["--data", str(data), "--out", str(out), "--preset", "tiny", "--variants", "traj_only,bc,sac_bc"])
    card = json.loads((out / "training.json").read_text())
    man = json.loads((out / "manifest.json").read_text())
    assert man["name"] == "dap-tiny" and man["horizon_steps"] == 8
    assert {"bev_encoder", "bev_decoder", "planner"} <= set(man["graphs"])
    par = card["parity"]
    assert par["scenes"] == 2 and par["equal"] + par["near_ties"] == 2 and par["equal"] >= 1
    ol = card["open_loop"]
    assert card["shipped"] == "sac_bc" and man["training"]["variant"] == "sac_bc"
    for v in ("traj_only", "bc"):
        abl = json.loads((out / "ablations" / v / "manifest.json").read_text())
        assert abl["training"]["variant"] == v and abl["name"].startswith("dap-tiny-")
    assert set(card["wall_s"]) >= {"vqvae", "train_traj_only", "train_bc", "train_sac_bc", "export"}
    for name in ("constant_velocity", "lane_constant_velocity", "traj_only", "bc", "sac_bc"):
        assert np.isfinite(ol[name]["ade"]) and "l2_avg" in ol[name] and "collision_rate" in ol[name]
    assert 0.0 <= ol["sac_bc"]["bev_token_acc"] <= 1.0
    # The action rule: the manifest names it, and every planner is scored under both rules.
    assert man["decoding"] == {"action": "expected"} and card["action_decode"] == "expected"
    other = card["open_loop_other_rule"]
    assert other["action_decode"] == "argmax" and set(other["metrics"]) == {"traj_only", "bc", "sac_bc"}
    assert all(np.isfinite(m["l2_4s"]) for m in other["metrics"].values())
    for k in ("critic", "actor", "bc", "cql"):
        assert np.isfinite(card["sac_bc_final_losses"][k])
    # The paired comparisons: on the same scenes, b − a agrees with the two rows' rates.
    assert set(card["paired"]) == {"bc-constant_velocity", "bc-lane_constant_velocity", "sac_bc-bc", "traj_only-bc"}
    pc = card["paired"]["sac_bc-bc"]
    assert pc["l2_4s"]["diff"] == pytest.approx(ol["sac_bc"]["l2_4s"] - ol["bc"]["l2_4s"])
    if ol["bc"]["collision_rate"] is not None:
        assert pc["collision"]["diff"] == pytest.approx(ol["sac_bc"]["collision_rate"] - ol["bc"]["collision_rate"])
        assert pc["collision"]["only_b"] - pc["collision"]["only_a"] == round(pc["collision"]["diff"] * pc["collision"]["scenes"])
    assert pc["l2_4s"]["groups"] == pc["l2_4s"]["scenes"] == card["eval_scenes"]  # one test scene per episode
    # The model card is rendered from the run's record.
    from dap_train.export import model_card

    model_card.main([str(out)])
    text = (out / "MODEL_CARD.md").read_text()
    assert "| constant velocity |" in text and "DAP traj-only" in text and "L2@4s" in text
    assert f"{card['train_scenes']:,} training scenes" in text
    assert "under the `expected` rule" in text and "under the `argmax` rule" in text
    assert "| SAC-BC − BC |" in text and "resamples of whole episodes" in text
    cfg, vq, pl = load_model(out)
    assert cfg.name == "dap-tiny" and cfg.horizon_steps == 8
    # The evaluation command on the saved model.
    from dap_train.eval.open_loop import metrics as open_loop_metrics

    capsys.readouterr()
    open_loop_metrics.main(["--data", str(data), "--model", str(out), "--limit", "3"])
    res = json.loads(capsys.readouterr().out)
    assert res["planner"]["scenes"] == 3 and np.isfinite(res["planner"]["ade"])
    assert set(res) == {"constant_velocity", "lane_constant_velocity", "planner"}
    # --rescore: the same weights scored again give the same record, and the manifests get
    # their rule back (here removed, as in a manifest written before the rule existed).
    saved = json.loads((out / "training.json").read_text())
    for p in [out / "manifest.json", out / "ablations" / "bc" / "manifest.json"]:
        m = json.loads(p.read_text())
        del m["decoding"]
        p.write_text(json.dumps(m))
    card = dict(saved, open_loop={}, open_loop_other_rule=None)
    (out / "training.json").write_text(json.dumps(card))
    main(["--data", str(data), "--out", str(out), "--rescore"])
    again = json.loads((out / "training.json").read_text())
    assert again["open_loop"] == saved["open_loop"]
    assert again["open_loop_other_rule"] == saved["open_loop_other_rule"]
    assert again["rescored"]["wall_s"] >= 0
    for p in [out / "manifest.json", out / "ablations" / "bc" / "manifest.json"]:
        m = json.loads(p.read_text())
        assert m["decoding"] == {"action": "expected"} and list(m).index("decoding") == list(m).index("actions") + 1
    model_card.main([str(out)])
    assert "--rescore" in (out / "MODEL_CARD.md").read_text()
    # --rescore --ship bc: BC becomes the model, SAC-BC an ablation; the scores stay the same.
    main(["--data", str(data), "--out", str(out), "--rescore", "--ship", "bc"])
    shipped = json.loads((out / "training.json").read_text())
    assert shipped["shipped"] == "bc" and shipped["reshipped"] == {"from": "sac_bc", "to": "bc"}
    assert shipped["open_loop"] == saved["open_loop"]
    assert shipped["parity"]["equal"] + shipped["parity"]["near_ties"] == 2
    assert json.loads((out / "manifest.json").read_text())["training"]["variant"] == "bc"
    assert json.loads((out / "ablations" / "sac_bc" / "manifest.json").read_text())["training"]["variant"] == "sac_bc"
    assert not (out / "ablations" / "bc").exists()
    cfg2, _, pl2 = load_model(out)
    ref = {k: v for k, v in torch.load(out / "checkpoint.pt", weights_only=True)["variants"]["bc"].items()}
    assert all(torch.equal(v, ref[k]) for k, v in pl2.state_dict().items())
    model_card.main([str(out)])
    text = (out / "MODEL_CARD.md").read_text()
    assert "--ship bc" in text and "`ablations/sac_bc/`" in text
    capsys.readouterr()
    # The steering diagnostics on the saved model, and on its SAC-BC ablation's graph.
    from dap_train.eval.open_loop import steering

    for extra in ([], ["--graph", str(out / "ablations" / "sac_bc" / "planner.onnx")]):
        steering.main(["--data", str(data), "--model", str(out), "--limit", "3", *extra])
        st = json.loads(capsys.readouterr().out)
        assert st["all"]["scenes"] == 3 and st["all"]["steps"] == 3 * 8
        assert 0.0 <= st["all"]["greedy_turn"] <= 1.0 and st["all"]["target_turn"] is not None
    # --rescore --eval-scenes N scores the first N scenes of the split instead, and says so; more
    # scenes than the split holds is refused, naming the count.
    n = shipped["eval_scenes"]
    main(["--data", str(data), "--out", str(out), "--rescore", "--eval-scenes", str(n - 1)])
    fewer = json.loads((out / "training.json").read_text())
    assert fewer["eval_scenes"] == n - 1 and fewer["open_loop"]["bc"]["scenes"] == n - 1
    assert fewer["paired"]["sac_bc-bc"]["l2_4s"]["scenes"] == n - 1
    model_card.main([str(out)])
    assert f"--rescore --eval-scenes {n - 1}" in (out / "MODEL_CARD.md").read_text()
    with pytest.raises(SystemExit, match=f"--eval-scenes asks for {n + 5}"):
        main(["--data", str(data), "--out", str(out), "--rescore", "--eval-scenes", str(n + 5)])
    with pytest.raises(SystemExit, match="expected a positive number"):
        main(["--data", str(data), "--out", str(out), "--rescore", "--eval-scenes", "0"])


def test_stage2_again_on_an_earlier_stage1(tmp_path):
    """--stage1-from reuses the VQ-VAE and the Stage-I planners of an earlier run (weights
    unchanged, not retrained) and trains Stage II again; a run without them is refused."""
    import pytest
    import torch

    from dap_train.train.pipeline import main

    data = tmp_path / "data"
    data.mkdir()
    _write_split(data, "train", 0, 2)
    _write_split(data, "test", 20_000_000, 1)
    first = tmp_path / "first"
    main(["--data", str(data), "--out", str(first), "--preset", "tiny", "--variants", "bc,sac_bc",
          "--ss-warmup", "0.25", "--ss-full", "0.5"])
    again = tmp_path / "again"
    main(["--data", str(data), "--out", str(again), "--preset", "tiny", "--variants", "bc,sac_bc",
          "--sac-steps", "3", "--stage1-from", str(first), "--sac", "sampled_bev=0.5", "--sac", "alpha=0.1"])
    a = torch.load(first / "checkpoint.pt", weights_only=True)
    b = torch.load(again / "checkpoint.pt", weights_only=True)
    assert set(b["stage1"]) == {"bc"}
    for k, v in a["stage1"]["bc"].items():
        assert torch.equal(v, b["stage1"]["bc"][k]), k
    for k, v in a["vqvae"].items():
        assert torch.equal(v, b["vqvae"][k]), k
    # Stage II did run: the shipped planner moved away from the reused BC weights.
    assert any(not torch.equal(v, b["planner"][k]) for k, v in b["stage1"]["bc"].items())
    card = json.loads((again / "training.json").read_text())
    first_card = json.loads((first / "training.json").read_text())
    assert card["stage1_from"] == str(first) and card["sac_steps"] == 3
    assert card["sac_bc_config"]["sampled_bev"] == 0.5 and card["sac_bc_config"]["alpha"] == 0.1
    assert first_card["sac_bc_config"]["sampled_bev"] == 1.0
    assert first_card["ss_warmup"] == card["ss_warmup"] == 0.25 and first_card["ss_full"] == card["ss_full"] == 0.5
    from dap_train.export import model_card

    model_card.main([str(again)])
    text = (again / "MODEL_CARD.md").read_text()
    assert "--sac alpha=0.1 --sac sampled_bev=0.5" in text and "--stage1-from" in text
    assert "--ss-warmup 0.25 --ss-full 0.5" in text and "staying at 1 for the last 50%" in text
    model_card.main([str(first)])
    assert "--sac " not in (first / "MODEL_CARD.md").read_text()
    assert card["wall_s"]["train_bc"] == first_card["wall_s"]["train_bc"] and "train_sac_bc" in card["wall_s"]
    assert card["vqvae"] == first_card["vqvae"] and card["final_losses"]["bc"] == first_card["final_losses"]["bc"]
    assert json.loads((again / "manifest.json").read_text())["name"] == "again"
    # BC's weights and scenes are the earlier run's: its scores are kept, and it is decoded again
    # under the model's rule only, for the paired comparison with the new SAC-BC.
    assert card["scores_reused"] == {"from": str(first), "variants": ["bc"], "decoded_again": ["bc"]}
    assert card["open_loop_other_rule"]["metrics"]["bc"] == first_card["open_loop_other_rule"]["metrics"]["bc"]
    assert card["open_loop"]["bc"] == first_card["open_loop"]["bc"]
    assert set(card["paired"]) == {"bc-constant_velocity", "bc-lane_constant_velocity", "sac_bc-bc"}
    assert "DAP BC (Stage I) rows are those of the earlier record" in text
    for bad, why in (("sampled=1", "KEY one of"), ("n_step=0.5", "n_step takes a value of type int"), ("alpha", "KEY=VALUE")):
        with pytest.raises(SystemExit, match=why):
            main(["--data", str(data), "--out", str(tmp_path / "x"), "--preset", "tiny", "--sac", bad])
    # A Stage-I tail at p = 1 on the earlier run's planners: they move, and the record and the card say so.
    tail = tmp_path / "tail"
    main(["--data", str(data), "--out", str(tail), "--preset", "tiny", "--variants", "bc", "--stage1-from", str(first),
          "--bc-tail-steps", "2", "--bc-tail-lr", "0.002"])
    c = torch.load(tail / "checkpoint.pt", weights_only=True)
    assert any(not torch.equal(v, c["stage1"]["bc"][k]) for k, v in a["stage1"]["bc"].items())
    tail_card = json.loads((tail / "training.json").read_text())
    assert "scores_reused" not in tail_card  # the tail changed the weights: scored again
    assert tail_card["bc_tail_steps"] == 2 and tail_card["bc_tail_lr"] == 0.002 and "train_bc_tail" in tail_card["wall_s"]
    model_card.main([str(tail)])
    text = (tail / "MODEL_CARD.md").read_text()
    assert "--bc-tail-steps 2 --bc-tail-lr 0.002" in text and "then 2 more steps at p = 1" in text
    assert "--bc-tail-steps" not in (first / "MODEL_CARD.md").read_text()
    with pytest.raises(SystemExit, match="already had 2 tail steps"):
        main(["--data", str(data), "--out", str(tmp_path / "x"), "--preset", "tiny", "--variants", "bc",
              "--stage1-from", str(tail), "--bc-tail-steps", "2"])
    with pytest.raises(SystemExit, match="--ss-full: .*warmup < full"):
        main(["--data", str(data), "--out", str(tmp_path / "x"), "--preset", "tiny", "--ss-warmup", "0.6",
              "--ss-full", "0.4"])
    assert not (tmp_path / "x").exists()
    for bad in (["--bc-tail-steps", "-1"], ["--bc-tail-steps", "2", "--bc-tail-lr", "0"]):
        with pytest.raises(SystemExit, match="expected a step count >= 0 and a learning rate > 0"):
            main(["--data", str(data), "--out", str(tmp_path / "x"), "--preset", "tiny", *bad])
    for bad in ("0", "-1e-3", "nan"):
        with pytest.raises(SystemExit, match="--bc-lr .*expected a finite learning rate > 0"):
            main(["--data", str(data), "--out", str(tmp_path / "x"), "--preset", "tiny", f"--bc-lr={bad}"])
    with pytest.raises(SystemExit, match="--bc-lr: .*--stage1-from"):
        main(["--data", str(data), "--out", str(tmp_path / "x"), "--preset", "tiny", "--variants", "bc",
              "--stage1-from", str(first), "--bc-lr", "0.0004"])
    bad_devices = ["tpu"] + ([] if torch.cuda.is_available() else ["cuda"])
    for bad in bad_devices:
        with pytest.raises(SystemExit, match=f"--device: device '{bad}': "):
            main(["--data", str(data), "--out", str(tmp_path / "x"), "--preset", "tiny", "--device", bad])
    assert not (tmp_path / "x").exists()
    assert json.loads((first / "training.json").read_text())["device"] == "cpu"
    # A round from earlier weights at a lower peak learning rate: it trains under it, and the record
    # and the card's command say so.
    low = tmp_path / "low"
    main(["--data", str(data), "--out", str(low), "--preset", "tiny", "--variants", "bc", "--init-from", str(first),
          "--bc-lr", "0.0004"])
    assert json.loads((low / "training.json").read_text())["bc_lr"] == 0.0004
    model_card.main([str(low)])
    text = (low / "MODEL_CARD.md").read_text()
    assert "--bc-lr 0.0004" in text and "peak lr 0.0004" in text
    assert "--bc-lr" not in (first / "MODEL_CARD.md").read_text()
    # Stage II on a prefix of the train split Stage I saw (--max-train): recorded, and named by the card.
    n = first_card["train_scenes"]
    part = tmp_path / "part"
    main(["--data", str(data), "--out", str(part), "--preset", "tiny", "--variants", "bc,sac_bc", "--sac-steps", "2",
          "--stage1-from", str(first), "--max-train", str(n - 1)])
    part_card = json.loads((part / "training.json").read_text())
    assert part_card["train_scenes"] == n and part_card["stage2_train_scenes"] == n - 1
    model_card.main([str(part)])
    assert f"Stage II on the first {n - 1:,} of the train scenes" in (part / "MODEL_CARD.md").read_text()
    assert "Stage II on the first" not in text
    # More scenes than Stage I saw is refused, naming the counts.
    more = tmp_path / "more"
    more.mkdir()
    _write_split(more, "train", 0, 3)
    (more / "test-00000.dapscene").symlink_to(data / "test-00000.dapscene")
    with pytest.raises(SystemExit, match=f"its Stage I saw {n} train scenes, .* has {n + 4}; --max-train N"):
        main(["--data", str(more), "--out", str(tmp_path / "x"), "--preset", "tiny", "--variants", "bc,sac_bc",
              "--stage1-from", str(first)])
    with pytest.raises(SystemExit, match="no Stage-I weights for \\['traj_only'\\]"):
        main(["--data", str(data), "--out", str(tmp_path / "x"), "--preset", "tiny",
              "--variants", "traj_only,bc,sac_bc", "--stage1-from", str(first)])


def test_a_v2_style_run_resumes_from_its_stage_cache(tmp_path, monkeypatch):
    """The tiny preset with the v2 settings (ego speed, an anisotropic latent grid, chained
    scheduled-sampling passes, learning curves): the manifest declares them, and a second run with
    the same stage cache trains nothing again and records the same scores and curves."""
    from dataclasses import replace

    from dap_train.train import pipeline as P
    from dap_train.train.sac_bc import SACBCConfig

    data = tmp_path / "data"
    data.mkdir()
    _write_split(data, "train", 0, 3)
    _write_split(data, "val", 10_000_000, 1)
    _write_split(data, "test", 20_000_000, 1)
    tiny = P.PRESETS["tiny"]
    v2 = replace(tiny, model={**tiny.model, "vq_strides": ((2, 2), (2, 2), (2, 1)), "ego_features": ("speed",),
                              "vq_vehicle_weight": 3.0, "vq_vehicle_dice": 1.0},
                 ss_passes=2, curve_every=4)
    monkeypatch.setitem(P.PRESETS, "tiny", v2)
    out = tmp_path / "models" / "dap-tiny"
    cache = P.run_cache(data, out, "tiny", 0, ("bc",), {}, SACBCConfig())
    assert cache != P.run_cache(data, out, "tiny", 1, ("bc",), {}, SACBCConfig())
    cache, seqs = tmp_path / "cache", tmp_path / "sequences"
    lines: list[str] = []
    first = P.run(data, out, "tiny", variants=("bc", "sac_bc"), cache=cache, seq_cache=seqs, log=lines.append)
    man = json.loads((out / "manifest.json").read_text())
    assert man["ego_state"]["features"] == [{"name": "speed", "offset": 0.0, "scale": 0.1}]
    assert man["graphs"]["planner"]["inputs"][-1] == "ego_state"
    assert man["bev_grid"] == [8, 8] and man["bev_tokens_per_step"] == 64
    assert [p["step"] for p in first["curves"]["bc"]] == [4, 8, 12]
    assert all("val" in p for p in first["curves"]["bc"])
    assert "val_vehicles_found" in first["vqvae"]
    assert {p.name for p in cache.iterdir()} == {"vqvae.pt", "stage1_bc.pt", "stage1_bc.walltime",
                                                 "scores_bc.pt", "stage2_sac_bc.pt", "scores_sac_bc.pt"}
    assert len(list(seqs.glob("*.pt"))) == 1
    lines.clear()
    second = P.run(data, out, "tiny", variants=("bc", "sac_bc"), cache=cache, seq_cache=seqs, log=lines.append)
    for said in ("VQ-VAE from", f"training sequences of {data} from", "resumed at step 12/12", "[bc] scores from",
                 "[sac_bc] Stage II from", "[sac_bc] scores from"):
        assert any(said in m for m in lines), said
    assert second["open_loop"] == first["open_loop"] and second["curves"] == first["curves"]
    assert second["sac_bc_final_losses"] == first["sac_bc_final_losses"]
    # A DAgger round on the same VQ-VAE (--init-from, --extra-data): its own stage cache, but the
    # logged scenes' sequences are read from the shared cache; only the relabelled states are new.
    extra = tmp_path / "dagger"
    extra.mkdir()
    n_extra = _write_split(extra, "train", 30_000_000, 1)
    lines.clear()
    rnd = P.run(data, tmp_path / "models" / "dap-tiny-r1", "tiny", variants=("bc",), cache=tmp_path / "cache-r1",
                seq_cache=seqs, extra_data=(extra,), init_from=out, log=lines.append)
    assert any(f"training sequences of {data} from" in m for m in lines)
    assert not any(f"training sequences of {extra} from" in m for m in lines)
    assert rnd["train_sequences"] == first["train_sequences"] + n_extra and len(list(seqs.glob("*.pt"))) == 2
    assert rnd["init_from"] == str(out) and rnd["extra_data"] == [str(extra)]
    # The round's traj-only ablation starts from the same (bc) weights as the round's bc, in a
    # stage cache of its own; so does a Stage II on another run's Stage I.
    key = lambda **kw: P.run_cache(data, out, "tiny", 0, ("traj_only",), {}, SACBCConfig(), **kw)
    assert len({key(), key(init_from=out), key(init_from=out, init_variant="bc"), key(stage1_from=out)}) == 4
    lines.clear()
    abl = P.run(data, tmp_path / "models" / "dap-tiny-r1-traj", "tiny", variants=("traj_only",), seq_cache=seqs,
                extra_data=(extra,), init_from=out, init_variant="bc", log=lines.append)
    assert abl["init_variant"] == "bc" and any("each from its bc weights" in m for m in lines)
    with pytest.raises(SystemExit, match="no Stage-I weights for"):
        P.run(data, tmp_path / "models" / "x", "tiny", variants=("traj_only",), seq_cache=seqs, init_from=out)
    # Another VQ-VAE tokenizes the same scenes to other codes: another key.
    from dap_train.model.vqvae import VQVAE
    from dap_train.train.rewards import RewardConfig
    from dap_train.train.run_files import load_model
    from dap_train.train.sequences import source_key, weights_digest

    cfg, vq, _ = load_model(out)
    torch.manual_seed(1)
    keys = {source_key(cfg, weights_digest(m), data, None, RewardConfig(), None, True) for m in (vq, VQVAE(cfg))}
    assert len(keys) == 2
    from dap_train.export.model_card import render

    text = render(out)
    assert "### Learning curves" in text and (out / "learning_curves.png").stat().st_size > 1000
    assert "--ss-passes 2 --curve-every 4" in text and "copy-last" in text
    # The round's command says where its VQ-VAE came from, not a VQ-VAE training it did not have.
    rtext = render(tmp_path / "models" / "dap-tiny-r1")
    assert f"--init-from {out}" in rtext and f"--extra-data {extra}" in rtext
    assert "--vq-steps" not in rtext and "--vq-steps" in text
    assert "--init-variant bc" in render(tmp_path / "models" / "dap-tiny-r1-traj")
