"""The attention window of the planner graph (form 2): the third axis of `attention_mask`
bool[B, S, KV] is dynamic, and each layer's `Attention` reads only the first KV positions of its
cache (a `Slice` of the present keys and values, after `TensorScatter` has written the call's new
positions). A caller passes KV = max over the call's rows of write_index + S (any KV with
w + S ≤ KV ≤ CAP for every row gives the same result), so the early calls of a plan, whose rows
have written a fraction of the cache, do not reduce over the unwritten rest. The caches stay
[B, h, CAP, d], bound in place. With KV = CAP the graph is the full-capacity graph.

`window_attention` rewrites a built graph; `build_planner_graph` applies it, and

    python -m dap_train.export.window MODEL_DIR [MODEL_DIR ...]

rewrites a model directory's `planner.onnx` (and `planner.int8.onnx`, when it has one) in place,
with the same weights: each rewritten graph is checked against the graph it replaces on random
calls (rows at different write indices in one batch, the old graph at KV = CAP, the new one at
the call's window) before anything is written, and the manifest's sha256 entries are updated
(`quantization.source_sha256` too, when it named the fp32 planner). A graph that is already
windowed is left as it is.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper

MASK = "attention_mask"
KV_AXIS = "kv"
PROP = "dap.attention_window"
MAX_DIFF = 1e-5  # the rewritten graph against the original, logits and caches


def _mask_input(graph: onnx.GraphProto) -> onnx.ValueInfoProto:
    for i in graph.input:
        if i.name == MASK:
            return i
    raise ValueError(f"the planner graph has no {MASK} input")


def is_windowed(model: onnx.ModelProto) -> bool:
    """Whether the graph's attention_mask has a dynamic third axis (the window form)."""
    dims = _mask_input(model.graph).type.tensor_type.shape.dim
    if len(dims) != 3:
        raise ValueError(f"{MASK} has {len(dims)} axes, expected [batch, seq, capacity]")
    return not dims[2].HasField("dim_value")


def window_attention(model: onnx.ModelProto) -> onnx.ModelProto:
    """The graph with a dynamic mask width and each `Attention`'s keys and values cut to it; the
    graph itself when it is already windowed. Changes `model` in place and returns it."""
    g = model.graph
    if is_windowed(model):
        return model
    attn = [n for n in g.node if n.op_type == "Attention"]
    if not attn:
        raise ValueError("the planner graph has no Attention node")
    for n in attn:
        if len(n.input) < 4 or n.input[3] == "":
            raise ValueError(f"{n.name}: an Attention without a mask input")
    dim = _mask_input(g).type.tensor_type.shape.dim[2]
    dim.ClearField("dim_value")
    dim.dim_param = KV_AXIS
    # The mask width, and the Slice bounds [0, width) on the cache's position axis.
    head = [
        helper.make_node("Shape", [MASK], ["kv_window.width"], name="kv_window.width", start=2, end=3),
        helper.make_node("Constant", [], ["kv_window.start"], name="kv_window.start",
                         value=helper.make_tensor("kv_window.start", TensorProto.INT64, [1], [0])),
        helper.make_node("Constant", [], ["kv_window.axis"], name="kv_window.axis",
                         value=helper.make_tensor("kv_window.axis", TensorProto.INT64, [1], [2])),
    ]
    nodes = list(head)
    for n in g.node:
        if n.op_type == "Attention":
            for j in (1, 2):  # keys, values
                src = n.input[j]
                out = f"{src}.window"
                nodes.append(helper.make_node("Slice", [src, "kv_window.start", "kv_window.width", "kv_window.axis"],
                                              [out], name=f"{n.name}.{'key' if j == 1 else 'value'}_window"))
                n.input[j] = out
        nodes.append(n)
    del g.node[:]
    g.node.extend(nodes)
    props = {p.key: p.value for p in model.metadata_props}
    props[PROP] = "1"
    helper.set_model_props(model, props)
    return model


# ---- checking a rewrite ---------------------------------------------------------------------------


def _session(model: onnx.ModelProto):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.intra_op_num_threads = 1
    so.log_severity_level = 3  # TensorScatter warns that it copies caches passed as plain inputs
    return ort.InferenceSession(model.SerializeToString(), so, providers=["CPUExecutionProvider"])


def compare(old: onnx.ModelProto, new: onnx.ModelProto, calls: int = 6, seed: int = 0) -> float:
    """The largest difference of logits and present caches between `old` at KV = CAP and `new` at
    each call's window, over `calls` random calls of three rows at different write indices."""
    a, b = _session(old), _session(new)
    ins = {i.name: i for i in a.get_inputs()}
    cache_names = [n for n in ins if n.startswith("past_")]
    _, heads, cap, hd = ins[cache_names[0]].shape
    rng = np.random.default_rng(seed)
    worst = 0.0
    for c in range(calls):
        s, rows = int(rng.integers(3, 12)), 3
        w = rng.integers(0, cap - s + 1, rows)
        w[0] = 0 if c == 0 else w[0]
        mask = np.zeros((rows, s, cap), bool)
        for r in range(rows):
            mask[r, :, : w[r]] = True
            for i in range(s):
                mask[r, i, w[r]: w[r] + i + 1] = True
        # Small ids are valid in every vocabulary, step and slot range.
        feeds = {"input_ids": rng.integers(0, 8, (rows, s)), "step_ids": rng.integers(0, 4, (rows, s)),
                 "slot_ids": rng.integers(0, 2, (rows, s)), "type_ids": rng.integers(0, 4, (rows, s)),
                 "write_index": w.astype(np.int64), "logit_index": np.arange(0, rows * s, 2, dtype=np.int64)}
        for n in cache_names:
            feeds[n] = rng.standard_normal((rows, heads, cap, hd)).astype(np.float32)
        if "ego_state" in ins:
            feeds["ego_state"] = rng.standard_normal((rows, ins["ego_state"].shape[1])).astype(np.float32)
        width = int(w.max()) + s
        ra = a.run(None, {**feeds, MASK: mask})
        rb = b.run(None, {**feeds, MASK: np.ascontiguousarray(mask[:, :, :width])})
        for x, y in zip(ra, rb):
            worst = max(worst, float(np.abs(x - y).max()) if x.size else 0.0)
    return worst


def rewrite_dir(model_dir: Path) -> list[str]:
    """Rewrites MODEL_DIR's planner graphs in place (see the module docstring); what it did, one
    line per graph."""
    from dap_train.export.onnx import _sha256, check_loads

    man_path = model_dir / "manifest.json"
    try:
        manifest = json.loads(man_path.read_text())
        graphs = manifest["graphs"]
    except (OSError, ValueError, KeyError) as e:
        raise SystemExit(f"{man_path}: not a model manifest: {e}") from e
    if manifest.get("schema_version") != 2:
        raise SystemExit(f"{man_path}: schema_version {manifest.get('schema_version')}, the window rewrites form 2 "
                         "(python -m dap_train.export.reform first)")
    done, rewritten = [], False
    old_fp32 = graphs["planner"]["sha256"]
    for key in ("planner", "planner_int8"):
        if key not in graphs:
            continue
        path = model_dir / graphs[key]["file"]
        if _sha256(path) != graphs[key]["sha256"]:
            raise SystemExit(f"{path}: its sha256 does not match the manifest's graphs.{key}")
        model = onnx.load(str(path))
        if is_windowed(model):
            done.append(f"{path}: already windowed")
            continue
        original = onnx.load(str(path))
        window_attention(model)
        try:
            onnx.checker.check_model(model, full_check=True)
        except onnx.checker.ValidationError as e:
            raise SystemExit(f"{path}: the windowed graph does not pass onnx.checker: {e}") from e
        diff = compare(original, model)
        if not diff <= MAX_DIFF:
            raise SystemExit(f"{path}: the windowed graph differs from the original by {diff:.2e} (> {MAX_DIFF})")
        tmp = path.with_name(f".{path.name}.new")
        try:
            onnx.save_model(model, str(tmp))
            check_loads(tmp)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        graphs[key]["sha256"] = _sha256(path)
        rewritten = True
        done.append(f"{path}: windowed (largest difference against the original {diff:.1e})")
    if not rewritten:
        return done  # the manifest stays as it is
    q = manifest.get("quantization")
    if isinstance(q, dict) and q.get("source_sha256") == old_fp32:
        q["source_sha256"] = graphs["planner"]["sha256"]
    man_path.write_text(json.dumps(manifest, indent=2) + "\n")
    return done


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model_dirs", type=Path, nargs="+")
    a = ap.parse_args(argv)
    for d in a.model_dirs:
        for line in rewrite_dir(d):
            print(line)


if __name__ == "__main__":
    sys.exit(main())
