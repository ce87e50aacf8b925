"""The planner graph, form 2: its structure, its equality with the PyTorch reference
(Planner.forward_capacity), the batch invariance the server relies on, the mask of a call, the
committed models, and the form-1 → form-2 converter."""
import collections
import hashlib
import json

import numpy as np
import onnx
import pytest
import torch

from conftest import ROOT
from dap_train.export.planner_graph import build_planner_graph, planner_inputs, planner_outputs, save_planner_graph
from dap_train.model.decode import OrtBackend, TorchBackend
from dap_train.model.layout import Layout, Tokens
from dap_train.model.planner import Planner, capacity_mask
from dap_train.model.vocab import TYPE_ACTION, TYPE_BEV, TYPE_COMMAND, TYPE_QUERY

MODEL_DIRS = ["models/dap-fixture", "models/dap-small", "models/dap-small/ablations/sac_bc",
              "models/dap-small/ablations/traj_only", "models/dap-v2", "models/dap-v2/ablations/sac_bc",
              "models/dap-v2/ablations/traj_only"]


@pytest.fixture(params=[(), ("speed",)], ids=["plain", "ego_state"])
def tiny_planner(tiny_cfg, request):
    """The tiny planner without and with the ego-state input."""
    import dataclasses

    torch.manual_seed(3)
    pl = Planner(dataclasses.replace(tiny_cfg, ego_features=request.param)).eval()
    with torch.no_grad():  # larger weights than the initialisation, so that routing and attention vary
        for p in pl.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return pl


@pytest.fixture
def tiny_graph(tiny_planner, tmp_path):
    path = tmp_path / "planner.onnx"
    save_planner_graph(tiny_planner, path)
    return path


# ---- the mask of a call --------------------------------------------------------------------


def test_capacity_mask_rules(tiny_cfg):
    lay = Layout(tiny_cfg)
    M, W, cap, pad = lay.M, lay.width, lay.kv_capacity(), lay.vocab.pad_id
    assert cap == (lay.H + lay.T) * W + 1
    flags = lambda t: [i == pad for i in t.ids]
    # Call (a) of step 2: [A_1, Q x M].
    a = lay.action(1, 5) + lay.query_block(2)
    w = lay.step_write_index(2)
    m = capacity_mask(a.types, a.steps, w, cap, pad=flags(a)).numpy()
    assert m.shape == (W, cap)
    assert m[:, :w].all(), "every row sees every real token before the write index"
    assert not m[:, w + W:].any(), "nothing after the new block"
    new = m[:, w:w + W]
    assert new[0, 0] and not new[0, 1:].any(), "a real token sees no query"
    assert new[1:, :].all(), "a query sees the earlier real token and every query of its step"
    # Call (b) of step 2: [V_2 x M, PAD], written over the Q block.
    b = lay.bev_block(2, list(range(M))) + lay.pad(2)
    assert b.ids[-1] == pad and b.types[-1] == TYPE_ACTION and b.steps[-1] == lay.future_step(2)
    m = capacity_mask(b.types, b.steps, w + 1, cap, pad=flags(b)).numpy()
    assert m[:, :w + 1].all() and not m[:, w + 1 + W:].any()
    new = m[:, w + 1:w + 1 + W]
    assert new[:M, :M].all(), "a BEV block is bidirectional within its step"
    assert not new[:M, M].any(), "no other position attends to the PAD"
    assert new[M, :M + 1].all(), "the PAD attends causally, itself included"
    # A prefill chunk j > 0: [A_{-H+j}, V_{-H+j+1}].
    prefix = lay.prefix(1, [list(range(M))] * lay.H, [3] * lay.H)
    (w0, c0), (w1, c1) = lay.prefill_chunks(prefix)[:2]
    assert (w0, w1) == (0, W) and c0.types[0] == TYPE_COMMAND and c1.types[0] == TYPE_ACTION
    m = capacity_mask(c1.types, c1.steps, w1, cap).numpy()
    new = m[:, w1:w1 + W]
    assert new[0, 0] and not new[0, 1:].any(), "the action is causal"
    assert new[1:, :].all(), "the V block sees the action before it and itself bidirectionally"
    # Chunk 0: the command sees only itself; V_{-H+1} sees the command and its block.
    m = capacity_mask(c0.types, c0.steps, 0, cap).numpy()
    assert m[0, 0] and not m[0, 1:].any() and m[1:, :W].all() and not m[:, W:].any()
    # The PAD rule holds wherever a PAD sits, also before queries and real tokens.
    t = Tokens().push(pad, 5, 0, TYPE_ACTION).push(7, 5, 0, TYPE_BEV).push(lay.vocab.query_id, 5, 0, TYPE_QUERY)
    m = capacity_mask(t.types, t.steps, 0, 3, pad=flags(t)).numpy()
    assert m.tolist() == [[True, False, False], [False, True, False], [False, True, True]]
    with pytest.raises(ValueError, match="outside the capacity"):
        capacity_mask(b.types, b.steps, cap - W + 1, cap)
    with pytest.raises(ValueError, match="pad flags"):
        capacity_mask(b.types, b.steps, 0, cap, pad=[False])


# ---- the graph's structure -----------------------------------------------------------------


def _producers(g: onnx.GraphProto) -> dict[str, onnx.NodeProto]:
    return {o: n for n in g.node for o in n.output}


def check_form2_structure(model: onnx.ModelProto, n_layers: int, n_experts: int, capacity: int) -> None:
    g = model.graph
    ego = bool(g.input) and g.input[-1].name == "ego_state"
    ops = collections.Counter(n.op_type for n in g.node)
    assert all(op.domain in ("", "ai.onnx") and op.version == 24 for op in model.opset_import)
    assert all(n.domain in ("", "ai.onnx") for n in g.node), "standard operators only"
    assert ops["Concat"] == 0, "no Concat anywhere, so none on the cache path"
    assert ops["Attention"] == n_layers, "one fused Attention per layer"
    assert ops["TensorScatter"] == 2 * n_layers
    assert [i.name for i in g.input] == planner_inputs(n_layers, ego)
    assert [o.name for o in g.output] == planner_outputs(n_layers)
    assert not g.initializer or all(not i.HasField("data_location") or i.data_location == 0 for i in g.initializer)
    dims = lambda v: [d.dim_param or d.dim_value for d in v.type.tensor_type.shape.dim]
    io = {v.name: dims(v) for v in [*g.input, *g.output]}
    assert io["input_ids"] == ["batch", "seq"] and io["write_index"] == ["batch"]
    # The attention window: the mask's width is dynamic (≤ CAP), the caches' is fixed.
    assert io["attention_mask"] == ["batch", "seq", "kv"] and io["logit_index"] == ["n_logits"]
    assert io["logits"][0] == "n_logits"
    prod = _producers(g)
    attn = [n for n in g.node if n.op_type == "Attention"]
    for i in range(n_layers):
        for kv in ("key", "value"):
            assert io[f"past_{kv}_{i}"][2] == io[f"present_{kv}_{i}"][2] == capacity
            w = prod[f"present_{kv}_{i}"]
            assert w.op_type == "TensorScatter" and list(w.input) == [f"past_{kv}_{i}", w.input[1], "write_index"]
            assert {a.name: a for a in w.attribute}["axis"].i == 2
            assert {a.name: a for a in w.attribute}["mode"].s == b"linear"
        # Attention reads the written caches cut to the mask's width, under the call's mask.
        for j, kv in ((1, "key"), (2, "value")):
            cut = prod[attn[i].input[j]]
            assert cut.op_type == "Slice" and cut.input[0] == f"present_{kv}_{i}"
            width = prod[cut.input[2]]
            assert width.op_type == "Shape" and list(width.input) == ["attention_mask"]
            assert {a.name: a.i for a in width.attribute} == {"start": 2, "end": 3}
        assert prod[attn[i].input[3]].input[0] == "attention_mask"
    # Sparse MoE: each expert runs on the rows NonZero picked (a Gather), and adds into the output.
    assert ops["NonZero"] == ops["ScatterND"] == n_layers * n_experts
    assert all({a.name: a for a in n.attribute}["reduction"].s == b"add" for n in g.node if n.op_type == "ScatterND")
    gelus = [n for n in g.node if n.op_type == "Gelu" and not n.output[0].startswith("ego")]
    assert len(gelus) == n_layers * n_experts
    for gelu in gelus:
        assert {a.name: a for a in gelu.attribute}["approximate"].s == b"none"
        node = prod[gelu.input[0]]
        while node.op_type != "MatMul":
            node = prod[node.input[0]]
        gather = prod[node.input[0]]
        assert gather.op_type == "Gather", "an expert's fc1 runs on the gathered routed rows only"
        idx = prod[gather.input[1]]
        assert prod[idx.input[0]].op_type == "NonZero"


def test_graph_structure_and_loading(tiny_planner, tiny_graph):
    import onnxruntime as ort

    cfg = tiny_planner.cfg
    model = onnx.load(str(tiny_graph))
    onnx.checker.check_model(model, full_check=True)
    check_form2_structure(model, cfg.n_layers, cfg.n_experts, tiny_planner.kv_capacity())
    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    ort.InferenceSession(str(tiny_graph), so, providers=["CPUExecutionProvider"])
    # The builder is deterministic: the same weights give the same bytes.
    assert build_planner_graph(tiny_planner).SerializeToString() == model.SerializeToString()


# ---- ONNX Runtime against the PyTorch reference, rows at different write positions ------------


def _mixed_batch(lay: Layout, rng: np.random.Generator):
    """Rows at four different places of a plan: prefill chunks 0 and H-1, call (a) of step 2 and
    the last call (b). Returns the inputs of one call (S = W) and each row's logit positions."""
    M, W, cap, pad = lay.M, lay.width, lay.kv_capacity(), lay.vocab.pad_id
    prefix = lay.prefix(2, rng.integers(0, lay.vocab.n_codes, (lay.H, M)).tolist(),
                        rng.integers(0, lay.vocab.n_actions, lay.H).tolist())
    chunks = lay.prefill_chunks(prefix)
    rows = [(chunks[0][0], chunks[0][1], []), (chunks[-1][0], chunks[-1][1], []),
            (lay.step_write_index(2), lay.action(1, 7) + lay.query_block(2), list(range(1, M + 1))),
            (lay.step_write_index(lay.T) + 1, lay.bev_block(lay.T, rng.integers(0, lay.vocab.n_codes, M).tolist())
             + lay.pad(lay.T), [M - 1])]
    assert rows[-1][0] + W == cap, "the last call writes up to CAP - 1"
    arr = lambda f: np.array([getattr(r, f) for _, r, _ in rows], np.int64)
    mask = np.stack([capacity_mask(r.types, r.steps, w, cap, pad=[i == pad for i in r.ids]).numpy() for w, r, _ in rows])
    write = np.array([w for w, _, _ in rows], np.int64)
    return (arr("ids"), arr("steps"), arr("slots"), arr("types"), mask, write), [p for _, _, p in rows]


def _ego(lay: Layout, batch: int, rng) -> np.ndarray | None:
    """Per-row ego-state inputs (different speeds), or None for a planner without them."""
    f = len(lay.cfg.ego_features)
    return rng.uniform(0.0, 3.0, (batch, f)).astype(np.float32) if f else None


def _random_cache(backend, batch: int, rng):
    keys, values = backend.new_cache(batch)
    for a in (*keys, *values):
        a[...] = rng.standard_normal(a.shape).astype(np.float32)  # stale values past the frontier too
    return keys, values


def _copy(cache):
    return [a.copy() for a in cache[0]], [a.copy() for a in cache[1]]


def _windowed(inputs, S):
    """A call's inputs with the mask cut to the attention window: up to the last new position of
    its rows (max write_index + S), as the server passes it to a windowed graph."""
    *tokens, mask, write = inputs
    width = int(write.max()) + S
    return (*tokens, np.ascontiguousarray(mask[:, :, :width]), write)


def _flat(positions, S):
    return np.array([b * S + p for b, ps in enumerate(positions) for p in ps], np.int64)


def test_ort_equals_the_torch_reference_with_rows_at_different_write_positions(tiny_planner, tiny_graph):
    lay = Layout(tiny_planner.cfg)
    rng = np.random.default_rng(0)
    inputs, positions = _mixed_batch(lay, rng)
    ort_b, ref_b = OrtBackend(str(tiny_graph)), TorchBackend(tiny_planner)
    assert ort_b.capacity == ref_b.capacity == lay.kv_capacity()
    cache = _random_cache(ort_b, 4, rng)
    li = _flat(positions, lay.width)
    ego = _ego(lay, 4, rng)
    ref_logits, ref_cache = ref_b.run(*inputs, li, _copy(cache), ego_state=ego)
    mine = _copy(cache)
    logits, out = ort_b.run(*inputs, li, mine, ego_state=ego)
    assert out[0][0] is mine[0][0], "the present outputs are bound to the past buffers"
    assert logits.shape == (len(li), tiny_planner.vocab.size)
    np.testing.assert_allclose(logits, ref_logits, atol=1e-4, rtol=0)
    for a, b, c in zip([*out[0], *out[1]], [*ref_cache[0], *ref_cache[1]], [*cache[0], *cache[1]]):
        np.testing.assert_allclose(a, b, atol=1e-4, rtol=0)
        for r, w in enumerate(inputs[-1]):  # only the row's S positions at its write index change
            keep = np.ones(a.shape[2], bool)
            keep[w:w + lay.width] = False
            np.testing.assert_array_equal(a[r][:, keep], c[r][:, keep])
            assert not np.array_equal(a[r][:, ~keep], c[r][:, ~keep])
    # No logit positions at all (a prefill-only call) is a valid call.
    logits, _ = ort_b.run(*[x[:2] for x in inputs], np.zeros(0, np.int64), _copy(_random_cache(ort_b, 2, rng)),
                          ego_state=None if ego is None else ego[:2])
    assert logits.shape == (0, tiny_planner.vocab.size)
    if ego is not None:
        # The ego state reaches the rows with a command position (prefill chunk 0, row 0) and
        # only those.
        other = ego + 1.0
        logits2, out2 = ort_b.run(*inputs, li, _copy(cache), ego_state=other)
        changed = [not np.array_equal(out[0][0][r], out2[0][0][r]) for r in range(4)]
        assert changed == [True, False, False, False]


def test_the_ego_state_is_required_and_listed(tiny_cfg, tmp_path):
    import dataclasses

    cfg = dataclasses.replace(tiny_cfg, ego_features=("speed",))
    pl = Planner(cfg).eval()
    path = tmp_path / "planner.onnx"
    save_planner_graph(pl, path)
    g = onnx.load(str(path)).graph
    assert [i.name for i in g.input] == planner_inputs(cfg.n_layers, ego_state=True)
    assert g.input[-1].name == "ego_state"
    assert [d.dim_param or d.dim_value for d in g.input[-1].type.tensor_type.shape.dim] == ["batch", 1]
    with pytest.raises(ValueError, match="ego_state"):
        pl.embed(torch.zeros(1, 2, dtype=torch.long), torch.zeros(1, 2, dtype=torch.long),
                 torch.zeros(1, 2, dtype=torch.long), torch.zeros(1, 2, dtype=torch.long))


# ---- batch invariance: a row alone and in a batch, bitwise ------------------------------------


def check_bitwise_batch_invariance(graph_path, lay: Layout, threads: int, seed: int = 0) -> None:
    """Each row of a mixed batch (rows at different write positions, duplicated so the batch has
    7 rows) gives bitwise the same logits and present caches alone as in the batch. With the
    attention window each call passes the mask as the server does: the batch up to its last
    row's new positions (here the whole capacity), a row alone up to its own."""
    rng = np.random.default_rng(seed)
    backend = OrtBackend(str(graph_path), threads=threads)
    inputs, positions = _mixed_batch(lay, rng)
    order = [0, 1, 2, 3, 2, 0, 3]
    inputs = tuple(x[order] for x in inputs)
    if backend.kv_window:
        inputs = _windowed(inputs, lay.width)
    positions = [positions[i] for i in order]
    cache = _random_cache(backend, len(order), rng)
    for r in range(len(order)):  # duplicated rows differ in their cached past
        for a in (*cache[0], *cache[1]):
            a[r] += np.float32(r)
    ego = _ego(lay, len(order), rng)
    batch_logits, batch_cache = backend.run(*inputs, _flat(positions, lay.width), _copy(cache), ego_state=ego)
    offset = 0
    for r, pos in enumerate(positions):
        alone_cache = ([a[r:r + 1].copy() for a in cache[0]], [a[r:r + 1].copy() for a in cache[1]])
        alone = tuple(x[r:r + 1] for x in inputs)
        if backend.kv_window:
            alone = _windowed(alone, lay.width)
        logits, alone_cache = backend.run(*alone, np.array(pos, np.int64), alone_cache,
                                          ego_state=None if ego is None else ego[r:r + 1])
        got = batch_logits[offset:offset + len(pos)]
        offset += len(pos)
        if not np.array_equal(logits, got):
            raise AssertionError(f"{graph_path}, {threads} threads, row {r} (write index {inputs[-1][r]}): logits "
                                 f"differ alone and in the batch by up to {np.abs(logits - got).max():.3e}")
        for i, (a, b) in enumerate(zip([*alone_cache[0], *alone_cache[1]], [*batch_cache[0], *batch_cache[1]])):
            if not np.array_equal(a[0], b[r]):
                raise AssertionError(f"{graph_path}, {threads} threads, row {r}: cache {i} differs alone and in "
                                     f"the batch by up to {np.abs(a[0] - b[r]).max():.3e}")


@pytest.mark.parametrize("threads", [1, 2])
def test_a_row_is_bitwise_identical_alone_and_in_a_batch(tiny_planner, tiny_graph, threads):
    check_bitwise_batch_invariance(tiny_graph, Layout(tiny_planner.cfg), threads)


@pytest.mark.parametrize("model_dir", ["models/dap-fixture", "models/dap-small", "models/dap-v2"])
def test_committed_graphs_are_bitwise_batch_invariant(model_dir):
    from dap_train.config import config_from_manifest

    d = ROOT / model_dir
    cfg = config_from_manifest(json.loads((d / "manifest.json").read_text()))
    check_bitwise_batch_invariance(d / "planner.onnx", Layout(cfg), threads=2, seed=1)


# ---- the committed models --------------------------------------------------------------------


@pytest.mark.parametrize("model_dir", MODEL_DIRS)
def test_committed_models_are_form_2(model_dir):
    d = ROOT / model_dir
    man = json.loads((d / "manifest.json").read_text())
    L = man["model"]["n_layers"]
    W = man["bev_tokens_per_step"] + 1
    assert man["schema_version"] == 2
    assert man["kv_capacity"] == (man["history_steps"] + man["horizon_steps"]) * W + 1
    p = man["graphs"]["planner"]
    assert p["inputs"] == planner_inputs(L, "ego_state" in man) and p["outputs"] == planner_outputs(L)
    for g in man["graphs"].values():
        assert hashlib.sha256((d / g["file"]).read_bytes()).hexdigest() == g["sha256"], g["file"]
    model = onnx.load(str(d / "planner.onnx"))
    check_form2_structure(model, L, man["model"]["n_experts"], man["kv_capacity"])


# ---- the converter from form 1 ---------------------------------------------------------------


def test_reform_recovers_the_weights_of_a_form_1_graph(tiny_cfg, tmp_path):
    from dap_train.export import legacy_form, onnx as export
    from dap_train.export.reform import main, recover_state_dict
    from dap_train.model.vqvae import VQVAE

    torch.manual_seed(4)
    pl = Planner(tiny_cfg).eval()
    export.export_model(tiny_cfg, VQVAE(tiny_cfg).eval(), pl, tmp_path, extra={"training": {"note": "kept"}})
    # Turn the directory into a form-1 one, as models were before schema_version 2.
    legacy_form.export_planner(pl, tmp_path / "planner.onnx")
    man = json.loads((tmp_path / "manifest.json").read_text())
    del man["kv_capacity"]
    man["schema_version"] = 1
    man["graphs"]["planner"] = {"file": "planner.onnx", "sha256": export._sha256(tmp_path / "planner.onnx"),
                                "inputs": legacy_form.INPUTS, "outputs": legacy_form.OUTPUTS}
    (tmp_path / "manifest.json").write_text(json.dumps(man, indent=2) + "\n")
    bev = {f: (tmp_path / f).read_bytes() for f in ("bev_encoder.onnx", "bev_decoder.onnx")}
    state = recover_state_dict(tmp_path / "planner.onnx", Planner(tiny_cfg))
    assert set(state) == set(pl.state_dict())
    assert all(torch.equal(state[k], v) for k, v in pl.state_dict().items()), "recovered bit for bit"
    main([str(tmp_path), "--scenes", "2"])
    new = json.loads((tmp_path / "manifest.json").read_text())
    assert new["schema_version"] == 2 and new["kv_capacity"] == pl.kv_capacity()
    assert {k: v for k, v in new.items() if k not in ("schema_version", "kv_capacity", "graphs")} == \
        {k: v for k, v in man.items() if k not in ("schema_version", "graphs")}
    assert new["graphs"]["bev_encoder"] == man["graphs"]["bev_encoder"]
    assert all((tmp_path / f).read_bytes() == b for f, b in bev.items())
    assert (tmp_path / "planner.onnx").read_bytes() == build_planner_graph(pl).SerializeToString()
    with pytest.raises(SystemExit, match="only 1 is rewritten"):
        main([str(tmp_path)])


# ---- the attention window ------------------------------------------------------------------------


def test_the_window_rewrite_gives_the_built_graph_and_the_same_plans(tiny_planner, tmp_path):
    """A model directory exported before the window (a fixed-width mask) is rewritten in place:
    the graph becomes the one the builder now makes, its greedy plans are bitwise those of the old
    graph at the full width, and a second run leaves it as it is."""
    from dap_train.export import onnx as export
    from dap_train.export.window import is_windowed, main
    from dap_train.model.action_tokens import ActionTokenizer
    from dap_train.model.decode import Scene, decode
    from dap_train.model.vqvae import VQVAE

    cfg = tiny_planner.cfg
    export.export_model(cfg, VQVAE(cfg).eval(), tiny_planner, tmp_path)
    old = build_planner_graph(tiny_planner, window=False)
    assert not is_windowed(old)
    onnx.save_model(old, str(tmp_path / "planner.onnx"))
    man = json.loads((tmp_path / "manifest.json").read_text())
    man["graphs"]["planner"]["sha256"] = export._sha256(tmp_path / "planner.onnx")
    (tmp_path / "manifest.json").write_text(json.dumps(man, indent=2) + "\n")
    before = OrtBackend(str(tmp_path / "planner.onnx"))
    assert not before.kv_window
    main([str(tmp_path)])
    assert (tmp_path / "planner.onnx").read_bytes() == build_planner_graph(tiny_planner).SerializeToString()
    new = json.loads((tmp_path / "manifest.json").read_text())
    assert new["graphs"]["planner"]["sha256"] == export._sha256(tmp_path / "planner.onnx")
    assert {k: v for k, v in new.items() if k != "graphs"} == {k: v for k, v in man.items() if k != "graphs"}
    after = OrtBackend(str(tmp_path / "planner.onnx"))
    assert after.kv_window
    lay, tok = Layout(cfg), ActionTokenizer(cfg.actions, cfg.dt_s)
    rng = np.random.default_rng(5)
    scenes = [Scene(command=c, bev=np.zeros((lay.H, 1, 1, 1), np.uint8),
                    poses=np.cumsum(rng.uniform(0.5, 2.0, (lay.H, 3)) * [1, 0.05, 0.01], axis=0),
                    speeds=rng.uniform(0.0, 15.0, lay.H)) for c in (0, 1, 2)]
    codes = rng.integers(0, cfg.codebook_size, (3, lay.H, lay.M))
    calls = []

    class Widths(OrtBackend):
        def run(self, *args, **kwargs):
            calls.append(args[4].shape[2])
            return super().run(*args, **kwargs)

    a = decode(before, lay, tok, scenes, codes)
    b = decode(Widths(str(tmp_path / "planner.onnx")), lay, tok, scenes, codes)
    for x, y in zip(a, b):
        assert np.array_equal(x.bev_tokens, y.bev_tokens) and np.array_equal(x.action_tokens, y.action_tokens)
        assert np.array_equal(x.bev_logits, y.bev_logits) and np.array_equal(x.action_logits, y.action_logits)
    W, cap = lay.width, lay.kv_capacity()
    assert calls[0] == W and calls[-1] == cap, "the first call reads one block, the last the whole capacity"
    assert calls == sorted(calls) and len(set(calls)) > lay.H
    written = (tmp_path / "manifest.json").stat().st_mtime_ns
    main([str(tmp_path)])
    assert json.loads((tmp_path / "manifest.json").read_text()) == new
    assert (tmp_path / "manifest.json").stat().st_mtime_ns == written, "nothing to rewrite, nothing written"


def test_the_window_rewrite_refuses_a_graph_that_does_not_match_its_manifest(tiny_planner, tmp_path):
    from dap_train.export import onnx as export
    from dap_train.export.window import main
    from dap_train.model.vqvae import VQVAE

    export.export_model(tiny_planner.cfg, VQVAE(tiny_planner.cfg).eval(), tiny_planner, tmp_path)
    onnx.save_model(build_planner_graph(tiny_planner, window=False), str(tmp_path / "planner.onnx"))
    with pytest.raises(SystemExit, match="planner.onnx: its sha256 does not match"):
        main([str(tmp_path)])
