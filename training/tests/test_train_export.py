import hashlib
import json

import numpy as np
import pytest
import torch

from conftest import ROOT
from dap_train.data.synthetic import make_scene
from dap_train.export.onnx import export_model
from dap_train.model.action_tokens import ActionTokenizer
from dap_train.model.decode import OrtBackend, TorchBackend, decode, encode_scene_codes
from dap_train.model.layout import Layout
from dap_train.model.planner import Planner
from dap_train.model.vqvae import VQVAE
from dap_train.train.bc import (SequenceBatch, bc_terms, BCWeights, bf16_supported, codebook_stats, train_planner,
                             train_vqvae)


def test_vqvae_tokens_and_training_reduce_reconstruction(tiny_cfg):
    torch.manual_seed(0)
    cfg = tiny_cfg
    vq = VQVAE(cfg)
    frames = torch.from_numpy(np.concatenate([make_scene(cfg, i)[0].bev for i in range(20)]).astype(np.float32) / 255)
    tok = vq.eval().encode(frames[:4])
    assert tok.shape == (4, cfg.bev_tokens) and tok.dtype == torch.int64
    assert int(tok.min()) >= 0 and int(tok.max()) < cfg.codebook_size
    logs = []
    stats = train_vqvae(cfg, vq, frames, steps=120, batch=16, log=logs.append)
    first = float(logs[0].split("rec ")[1].split()[0])
    last = float(logs[-1].split("rec ")[1].split()[0])
    assert last < first
    assert stats["perplexity"] > 1.5, "dead-code restarts keep more than one code alive"
    assert set(stats["iou"]) == set(cfg.raster.channels)


def test_dead_codes_are_restarted_on_encoder_outputs():
    from dap_train.model.vqvae import Codebook

    torch.manual_seed(0)
    cb = Codebook(8, 4, decay=0.5)
    z = torch.randn(64, 4) + 10.0  # far from every initial code: one code wins everything
    for _ in range(5):
        cb.ema_update(z, cb.nearest(z))
    used = torch.bincount(cb.nearest(z), minlength=8)
    assert (used > 0).sum() > 1
    assert (cb.embed - 10.0).abs().mean() < 5.0, "restarted codes moved onto the data"


def test_codebook_stats():
    s = codebook_stats(torch.tensor([0, 1, 2, 3]), 8)
    assert abs(s["perplexity"] - 4) < 1e-5 and s["dead_codes"] == 4


def test_bc_terms_decrease_and_scheduled_sampling_runs(tiny_cfg):
    torch.manual_seed(0)
    cfg = tiny_cfg
    samples = [make_scene(cfg, i) for i in range(8)]
    vq, pl = VQVAE(cfg).eval(), Planner(cfg)
    sb = SequenceBatch(cfg, vq, [s for s, _ in samples], [m["future"] for _, m in samples])
    g = torch.Generator().manual_seed(0)
    opt = torch.optim.AdamW(pl.parameters(), lr=3e-3)
    idx = torch.arange(8)
    losses = []
    for it in range(25):
        loss, parts = bc_terms(pl, sb, idx, BCWeights(), p_sample=it / 24, g=g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0]
    assert BCWeights().traj > BCWeights().bev


def test_train_planner_follows_the_early_full_schedule(tiny_cfg):
    cfg = tiny_cfg
    samples = [make_scene(cfg, i) for i in range(4)]
    sb = SequenceBatch(cfg, VQVAE(cfg).eval(), [s for s, _ in samples], [m["future"] for _, m in samples])
    lines: list[str] = []
    train_planner(Planner(cfg), sb, steps=10, batch=2, ss_warmup=0.2, ss_full=0.5, log=lines.append)
    p = {int(m.split()[1].split("/")[0]): float(m.split()[2][2:]) for m in lines}
    assert p[0] == 0.0 and p[2] == pytest.approx(0.2 / 2.7, abs=0.01) and p[4] == pytest.approx(2.2 / 2.7, abs=0.01) and p[6] == p[8] == p[9] == 1.0
    with pytest.raises(ValueError, match="warmup < full"):
        train_planner(Planner(cfg), sb, steps=10, ss_warmup=0.5, ss_full=0.5, log=lines.append)
    # The tail phase: p held at 1 and the learning rate constant, on every step.
    lines.clear()
    train_planner(Planner(cfg), sb, steps=5, batch=2, lr=3e-4, p_fixed=1.0, lr_constant=True, log=lines.append)
    assert len(lines) == 5 and all(" p=1.00 lr=3.00e-04 " in m for m in lines)


@pytest.mark.skipif(not bf16_supported(), reason="no native bfloat16 on this CPU")
def test_bf16_stage1_learns_and_keeps_float32_weights(tiny_cfg):
    cfg = tiny_cfg
    samples = [make_scene(cfg, i) for i in range(8)]
    vq = VQVAE(cfg).eval()
    sb = SequenceBatch(cfg, vq, [s for s, _ in samples], [m["future"] for _, m in samples])
    g = torch.Generator().manual_seed(0)

    def loss_of(pl):
        with torch.no_grad():
            return bc_terms(pl.train(), sb, torch.arange(8), BCWeights(), 0.0, g)[0].item()

    torch.manual_seed(0)
    pl = Planner(cfg)
    before = loss_of(pl)
    train_planner(pl, sb, steps=30, batch=8, lr=3e-3, bf16=True, log=lambda m: None)
    assert all(p.dtype == torch.float32 for p in pl.parameters()), "autocast must not cast the weights"
    assert loss_of(pl) < 0.8 * before


def test_export_onnx_matches_pytorch_and_manifest_checksums(tiny_cfg, tmp_path):
    torch.manual_seed(2)
    cfg = tiny_cfg
    vq, pl = VQVAE(cfg).eval(), Planner(cfg).eval()
    man = export_model(cfg, vq, pl, tmp_path)
    for g in man["graphs"].values():
        assert hashlib.sha256((tmp_path / g["file"]).read_bytes()).hexdigest() == g["sha256"]
    written = json.loads((tmp_path / "manifest.json").read_text())
    assert written["vocab"]["size"] == pl.vocab.size
    assert written["schema_version"] == 2 and written["kv_capacity"] == pl.kv_capacity() == Layout(cfg).kv_capacity()
    L = cfg.n_layers
    assert written["graphs"]["planner"]["inputs"] == [
        "input_ids", "step_ids", "slot_ids", "type_ids", "attention_mask", "write_index", "logit_index",
        *[f"past_{kv}_{i}" for i in range(L) for kv in ("key", "value")]]
    assert written["graphs"]["planner"]["outputs"] == ["logits", *[f"present_{kv}_{i}" for i in range(L) for kv in ("key", "value")]]
    # Exporting the same weights again keeps every file as it is.
    before = {g["file"]: (tmp_path / g["file"]).read_bytes() for g in man["graphs"].values()}
    export_model(cfg, vq, pl, tmp_path)
    assert all((tmp_path / f).read_bytes() == b for f, b in before.items())
    lay, tok = Layout(cfg), ActionTokenizer(cfg.actions, cfg.dt_s)
    scenes = [make_scene(cfg, 50 + i)[0] for i in range(3)]
    codes = encode_scene_codes(vq, scenes)
    import onnxruntime as ort
    enc = ort.InferenceSession(str(tmp_path / "bev_encoder.onnx"))
    bev = np.stack([s.bev for s in scenes]).astype(np.float32).reshape(-1, *scenes[0].bev.shape[1:]) / 255
    np.testing.assert_array_equal(enc.run(None, {"bev": bev})[0].reshape(codes.shape), codes)
    a = decode(TorchBackend(pl), lay, tok, scenes, codes)
    b = decode(OrtBackend(str(tmp_path / "planner.onnx")), lay, tok, scenes, codes)
    for x, y in zip(a, b):
        np.testing.assert_allclose(x.bev_logits, y.bev_logits, atol=1e-4)
        np.testing.assert_allclose(x.action_logits, y.action_logits, atol=1e-4)
        assert (x.action_tokens == y.action_tokens).all() or x.min_margin < 1e-3


def test_committed_fixture_tokens_reproduce_in_pytorch_and_onnxruntime():
    """Three-way parity, Python side: the committed checkpoint (PyTorch) and the committed graphs
    (ONNX Runtime) both give the committed greedy tokens; the Rust server test checks the third."""
    from dap_train.data.client_scene import scenes_from_fixture
    from dap_train.export.fixtures import load_checkpoint

    model_dir = ROOT / "models/dap-fixture"
    cfg, vq, pl = load_checkpoint(model_dir)
    fx = json.loads((ROOT / "tests/fixtures/parity.json").read_text())
    scenes = scenes_from_fixture(fx)
    lay, tok = Layout(cfg), ActionTokenizer(cfg.actions, cfg.dt_s)
    codes = encode_scene_codes(vq, scenes)
    ref = decode(TorchBackend(pl), lay, tok, scenes, codes)
    onx = decode(OrtBackend(str(model_dir / "planner.onnx")), lay, tok, scenes, codes)
    for s, r, o in zip(fx["scenes"], ref, onx):
        want = s["expected"]
        assert want["action_rule"] == cfg.action_decode == "argmax"
        assert r.action_tokens.tolist() == want["action_tokens"]
        assert r.bev_tokens.tolist() == want["bev_tokens"]
        assert o.action_tokens.tolist() == want["action_tokens"]
        assert o.bev_tokens.tolist() == want["bev_tokens"]
    # The other rule, which a request can ask the server for.
    other = fx["scenes"][0]["expected"]["other_rule"]["action_rule"]
    assert other == "expected"
    ref = decode(TorchBackend(pl), lay, tok, scenes, codes, action_rule=other)
    onx = decode(OrtBackend(str(model_dir / "planner.onnx")), lay, tok, scenes, codes, action_rule=other)
    differ = 0
    for s, r, o in zip(fx["scenes"], ref, onx):
        want = s["expected"]["other_rule"]
        assert r.action_tokens.tolist() == want["action_tokens"] == o.action_tokens.tolist()
        assert r.bev_tokens.tolist() == want["bev_tokens"] == o.bev_tokens.tolist()
        differ += want["action_tokens"] != s["expected"]["action_tokens"]
    assert differ > 0, "the two rules pick the same tokens on every fixture scene: the check would not tell them apart"


def test_committed_dap_small_tokens_reproduce_in_pytorch_and_onnxruntime():
    """The shipped model: its checkpoint (PyTorch) and its form-2 graph (ONNX Runtime) both give
    the committed greedy tokens of tests/fixtures/dap-small under both action rules."""
    from dap_train.data.client_scene import scenes_from_fixture
    from dap_train.train.run_files import load_model

    model_dir = ROOT / "models/dap-small"
    cfg, vq, pl = load_model(model_dir)
    fx = json.loads((ROOT / "tests/fixtures/dap-small/parity.json").read_text())
    assert fx["planner_sha256"] == json.loads((model_dir / "manifest.json").read_text())["graphs"]["planner"]["sha256"]
    scenes = scenes_from_fixture(fx)
    lay, tok = Layout(cfg), ActionTokenizer(cfg.actions, cfg.dt_s)
    codes = encode_scene_codes(vq, scenes)
    for rule, key in ((cfg.action_decode, None), ("argmax", "other_rule")):
        ref = decode(TorchBackend(pl), lay, tok, scenes, codes, action_rule=rule)
        onx = decode(OrtBackend(str(model_dir / "planner.onnx")), lay, tok, scenes, codes, action_rule=rule)
        for s, r, o in zip(fx["scenes"], ref, onx):
            want = s["expected"] if key is None else s["expected"][key]
            assert want["action_rule"] == rule
            assert r.action_tokens.tolist() == want["action_tokens"] == o.action_tokens.tolist()
            assert r.bev_tokens.tolist() == want["bev_tokens"] == o.bev_tokens.tolist()
            np.testing.assert_allclose(o.action_logits, r.action_logits, atol=1e-4, rtol=0)
