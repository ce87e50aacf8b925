"""The int8 planner graph (dap_train.export.quantize): static QDQ with fixed activation scales,
its agreement with the fp32 graph on the fixture scenes, the bitwise batch invariance the
server relies on (which dynamic quantization does not have), and the manifest entry."""
import collections
import hashlib
import json

import numpy as np
import onnx
import pytest
import torch

from conftest import ROOT
from dap_train.export import quantize as Q
from dap_train.export.planner_graph import planner_inputs, planner_outputs
from dap_train.model.layout import Layout
from test_planner_graph import check_bitwise_batch_invariance

MODEL_DIRS = ["models/dap-fixture", "models/dap-small"]
DYNAMIC_OPS = {"DynamicQuantizeLinear", "DynamicQuantizeMatMul", "MatMulInteger"}


def _manifest(d):
    return json.loads((d / "manifest.json").read_text())


def _optimized_ops(path, tmp_path) -> collections.Counter:
    """Op types of the graph ONNX Runtime runs (CPU, every optimisation, as the server loads it)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.optimized_model_filepath = str(tmp_path / "optimized.onnx")
    so.log_severity_level = 3
    ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    return collections.Counter(n.op_type for n in onnx.load(str(tmp_path / "optimized.onnx")).graph.node)


@pytest.fixture
def tiny_model(tiny_cfg, tmp_path):
    """A tiny model directory (random weights, larger than the initialisation so that routing
    and attention vary), its procedural scenes in a parity.json, and its int8 planner with
    nothing kept fp32."""
    from dap_train.data.synthetic import make_scene
    from dap_train.export.fixtures import scene_to_json
    from dap_train.export.onnx import export_model
    from dap_train.model.planner import Planner
    from dap_train.model.vqvae import VQVAE

    torch.manual_seed(5)
    pl = Planner(tiny_cfg).eval()
    with torch.no_grad():
        for p in pl.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    scenes = tmp_path / "scenes.json"
    scenes.write_text(json.dumps({"scenes": [scene_to_json(make_scene(tiny_cfg, 77 + i)[0], f"tiny-{i}", tiny_cfg)
                                             for i in range(3)]}))
    d = tmp_path / "model"
    export_model(tiny_cfg, VQVAE(tiny_cfg).eval(), pl, d, extra={"training": {"note": "kept"}},
                 int8="none", int8_scenes=[scenes])
    return d, scenes


# ---- the committed int8 graphs -------------------------------------------------------------


@pytest.mark.parametrize("model_dir", MODEL_DIRS)
def test_committed_int8_graph_is_static_qdq_and_runs_integer_matmuls(model_dir, tmp_path):
    d = ROOT / model_dir
    man = _manifest(d)
    q = man["quantization"]
    model = onnx.load(str(d / man["graphs"]["planner_int8"]["file"]))
    fp32 = onnx.load(str(d / man["graphs"]["planner"]["file"]))
    ops = collections.Counter(n.op_type for n in model.graph.node)
    weight_matmuls = Q.weight_matmuls(fp32)
    kept = set(q["fp32_nodes"])
    assert kept <= {m["node"] for m in weight_matmuls}
    n_int8 = len(weight_matmuls) - len(kept)
    assert n_int8 > 0 and Q.quantized_matmuls(model) == n_int8 == q["quantized_matmuls"]
    assert ops["MatMul"] == len(weight_matmuls), "the same MatMuls, quantized or kept"
    assert [(o.domain, o.version) for o in model.opset_import] == [("", 24)]
    assert all(n.domain == "" for n in model.graph.node), "standard operators only"
    assert not DYNAMIC_OPS & set(ops), "no scale computed at run time"
    # A quantized MatMul reads its weight through a DequantizeLinear of an integer initializer
    # and its activation through a QuantizeLinear → DequantizeLinear pair.
    inits = {i.name: i for i in model.graph.initializer}
    prod = {o: n for n in model.graph.node for o in n.output}
    seen = 0
    for n in model.graph.node:
        if n.op_type == "MatMul" and n.input[1] in prod:
            w, x = prod[n.input[1]], prod[n.input[0]]
            assert w.op_type == x.op_type == "DequantizeLinear", n.name
            assert inits[w.input[0]].data_type in (onnx.TensorProto.UINT8, onnx.TensorProto.INT8)
            assert len(inits[w.input[1]].dims) == 1 and inits[w.input[1]].dims[0] > 1, "per-channel weight scales"
            assert prod[x.input[0]].op_type == "QuantizeLinear"
            seen += 1
    assert seen == n_int8
    # Every scale and zero point is a constant of the graph.
    for n in model.graph.node:
        if n.op_type in ("QuantizeLinear", "DequantizeLinear"):
            assert n.input[1] in inits and n.input[2] in inits, n.name
    assert [i.name for i in model.graph.input] == planner_inputs(man["model"]["n_layers"], "ego_state" in man)
    assert [o.name for o in model.graph.output] == planner_outputs(man["model"]["n_layers"])
    # ONNX Runtime runs each quantized MatMul as an integer MatMul.
    run = _optimized_ops(d / "planner.int8.onnx", tmp_path)
    assert run["MatMulIntegerToFloat"] + run["QLinearMatMul"] == n_int8
    assert not DYNAMIC_OPS & set(run)


@pytest.mark.parametrize("model_dir", MODEL_DIRS)
def test_committed_int8_graph_agrees_with_fp32_on_the_fixture_scenes(model_dir):
    d = ROOT / model_dir
    ms = Q.ModelScenes(d, [ROOT / p for p in Q.DEFAULT_SCENES])
    ref = ms.decode_each(Q.OrtBackend(str(ms.fp32)))
    a = ms.compare(d / "planner.int8.onnx", ref)
    assert a["plans"] == 16
    for how in ("next_token", "free_running"):
        assert a[how]["action"] >= Q.MIN_ACTION_AGREEMENT, (how, a)
        assert a[how]["bev"] >= 0.9, (how, a)


@pytest.mark.parametrize("threads", [1, 2])
@pytest.mark.parametrize("model_dir", MODEL_DIRS)
def test_committed_int8_graphs_are_bitwise_batch_invariant(model_dir, threads):
    from dap_train.config import config_from_manifest

    d = ROOT / model_dir
    cfg = config_from_manifest(_manifest(d))
    check_bitwise_batch_invariance(d / "planner.int8.onnx", Layout(cfg), threads=threads, seed=1)


@pytest.mark.parametrize("model_dir", MODEL_DIRS)
def test_manifest_planner_int8_entry(model_dir):
    d = ROOT / model_dir
    man = _manifest(d)
    g = man["graphs"]
    e = g["planner_int8"]
    assert set(e) == {"file", "sha256", "inputs", "outputs"} and e["file"] == "planner.int8.onnx"
    assert hashlib.sha256((d / e["file"]).read_bytes()).hexdigest() == e["sha256"]
    assert e["inputs"] == g["planner"]["inputs"] and e["outputs"] == g["planner"]["outputs"]
    q = man["quantization"]
    assert q["method"] == "static" and q["format"] == "QDQ" and q["per_channel"] is True
    assert q["source_sha256"] == g["planner"]["sha256"], "quantized from the planner.onnx beside it"
    assert q["calibration_scene_count"] == 16 and q["calibration_scenes"] == Q.DEFAULT_SCENES
    assert Q.passes(q["agreement"])
    assert q["fp32_nodes"] == sorted(Q.excluded_nodes(onnx.load(str(d / "planner.onnx")), q["fp32_exclusion"],
                                                      man["model"]["n_layers"]))


# ---- static against dynamic, on a tiny model -----------------------------------------------------


@pytest.mark.parametrize("threads", [1, 2])
def test_static_int8_is_bitwise_batch_invariant(tiny_model, tiny_cfg, threads):
    d, _ = tiny_model
    check_bitwise_batch_invariance(d / "planner.int8.onnx", Layout(tiny_cfg), threads)


def test_dynamic_quantization_is_not_batch_invariant(tmp_path):
    """The same MatMuls quantized dynamically (scales over the whole input tensor of a call):
    a row's logits change with what shares its call."""
    from dap_train.config import config_from_manifest

    d = ROOT / "models/dap-fixture"
    path = tmp_path / "planner.dynamic.onnx"
    Q.quantize_dynamic_planner(d / "planner.onnx", path)
    ops = collections.Counter(n.op_type for n in onnx.load(str(path)).graph.node)
    assert ops["DynamicQuantizeLinear"] + ops["DynamicQuantizeMatMul"] > 0
    with pytest.raises(AssertionError, match="differ"):
        check_bitwise_batch_invariance(path, Layout(config_from_manifest(_manifest(d))), threads=2, seed=1)


# ---- writing it: export_model's option and the CLI ---------------------------------------------


def test_export_model_writes_the_int8_planner_and_the_cli_rewrites_it(tiny_model, tmp_path):
    d, scenes = tiny_model
    man = _manifest(d)
    assert man["graphs"]["planner_int8"]["sha256"] == hashlib.sha256((d / "planner.int8.onnx").read_bytes()).hexdigest()
    assert man["quantization"]["fp32_exclusion"] == "none" and man["quantization"]["fp32_nodes"] == []
    assert man["training"] == {"note": "kept"}
    # The CLI on the existing directory: only planner_int8 and quantization change.
    fp32 = (d / "planner.onnx").read_bytes()
    Q.main([str(d), "--calibration-scenes", str(scenes), "--exclude", "router+head", "--json",
            str(tmp_path / "out.json")])
    new = _manifest(d)
    strip = lambda m: {**{k: v for k, v in m.items() if k not in ("graphs", "quantization")},
                       "graphs": {k: v for k, v in m["graphs"].items() if k != "planner_int8"}}
    assert strip(new) == strip(man) and list(new) == list(man)
    assert (d / "planner.onnx").read_bytes() == fp32
    q = new["quantization"]
    assert q["fp32_exclusion"] == "router+head"
    kinds = {m["node"]: m["kind"] for m in Q.weight_matmuls(onnx.load(str(d / "planner.onnx")))}
    assert sorted(kinds[n] for n in q["fp32_nodes"]) == ["head"] + ["moe.router"] * new["model"]["n_layers"]
    assert Q.quantized_matmuls(onnx.load(str(d / "planner.int8.onnx"))) == len(kinds) - len(q["fp32_nodes"])
    assert new["graphs"]["planner_int8"]["sha256"] == hashlib.sha256((d / "planner.int8.onnx").read_bytes()).hexdigest()
    out = json.loads((tmp_path / "out.json").read_text())
    assert out["picked"] == "router+head" and out["measurements"] is None
    with pytest.raises(ValueError, match="unknown part"):
        Q.excluded_nodes(onnx.load(str(d / "planner.onnx")), "router+layer9", 2)


def test_pick_takes_the_smallest_set_that_passes_both_ways():
    def row(frac, ms, nxt, free, weights="uint8", method="static", name=None):
        return {"method": method, "weights": weights, "exclusion": name, "fp32_weight_fraction": frac,
                "call_ms": {"1": ms, "32": ms},
                "agreement": {"next_token": {"action": nxt}, "free_running": {"action": free}}}

    rows = {"none": row(0.0, 10, 0.99, 0.80, name="none"),  # fails free running
            "router": row(0.001, 10, 0.94, 0.99, name="router"),  # fails next token
            "a": row(0.2, 12, 0.96, 0.96, name="a"), "b": row(0.2, 11, 0.99, 0.97, name="b"),
            "c": row(0.5, 5, 1.0, 1.0, name="c"),
            "x": row(0.0, 1, 1.0, 1.0, weights="int8", name="x"), "dynamic": row(0.0, 1, 1.0, 1.0, method="dynamic")}
    assert Q.pick(rows) == "b", "the fewest fp32 weights, then the faster"
    assert Q.pick(rows, "int8") == "x"
    with pytest.raises(SystemExit, match="no exclusion set"):
        Q.pick({"none": rows["none"]})


def test_batch_feeds_repeats_rows_and_their_logit_positions():
    rows, s = 2, 3
    f = {"input_ids": np.arange(rows * s).reshape(rows, s), "logit_index": np.array([2, 5])}
    out = Q.batch_feeds([f], 5)
    assert out["input_ids"][:, 0].tolist() == [0, 3, 0, 3, 0]
    assert out["logit_index"].tolist() == [2, 5, 8, 11, 14]
