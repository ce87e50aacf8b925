"""The planner graph, form 2 (manifest schema_version 2): built node by node with onnx.helper from
a `Planner`'s weights, the contract of docs/ONNX_CONTRACT.md.

One call writes S new positions per row into fixed-capacity per-layer KV caches [B,h,CAP,d] at
the row's `write_index` (`TensorScatter`, so that a server can bind each present output to its
past input and update the cache in place) and attends over the whole capacity under the
caller's mask [B,S,KV] (the fused opset-24 `Attention`), where the mask's width KV ≤ CAP cuts the
keys and values each call reduces over (`dap_train.export.window`). Every row of a call reduces
over the same KV keys, whatever it is batched with, and positions beyond a row's own are masked. The MoE layers dispatch each token to its top-k
experts only (`NonZero`, `Gather`, `ScatterND` with reduction "add"). No `Concat` anywhere.

`Planner.forward_capacity` is the PyTorch reference of the same function.
"""
from __future__ import annotations

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper, numpy_helper

from dap_train.export.window import window_attention
from dap_train.model.planner import Planner

OPSET = 24
IR_VERSION = 11  # the IR of opset 24; ONNX Runtime 1.31 reads IR ≤ 13
LN_EPS = 1e-5

BATCH, SEQ, N_LOGITS = "batch", "seq", "n_logits"
TOKEN_INPUTS = ["input_ids", "step_ids", "slot_ids", "type_ids"]


EGO_INPUT = "ego_state"


def planner_inputs(n_layers: int, ego_state: bool = False) -> list[str]:
    """The graph's input names, in order; a model with ego features takes `ego_state` last."""
    cache = [f"past_{kv}_{i}" for i in range(n_layers) for kv in ("key", "value")]
    return [*TOKEN_INPUTS, "attention_mask", "write_index", "logit_index", *cache] + ([EGO_INPUT] if ego_state else [])


def planner_outputs(n_layers: int) -> list[str]:
    """The graph's output names, in order."""
    return ["logits", *[f"present_{kv}_{i}" for i in range(n_layers) for kv in ("key", "value")]]


class _Builder:
    """Nodes and initializers of one graph, with unique value names."""

    def __init__(self):
        self.nodes: list[onnx.NodeProto] = []
        self.inits: list[onnx.TensorProto] = []
        self._n = 0
        self._consts: dict[tuple, str] = {}

    def op(self, op_type: str, inputs: list[str], name: str, n_out: int = 1, **attrs) -> str | list[str]:
        self._n += 1
        outs = [name] if n_out == 1 else [f"{name}_{i}" for i in range(n_out)]
        self.nodes.append(helper.make_node(op_type, inputs, outs, name=f"{op_type}_{self._n}_{name}", **attrs))
        return outs[0] if n_out == 1 else outs

    def weight(self, name: str, t: torch.Tensor | np.ndarray) -> str:
        a = t.detach().cpu().numpy() if isinstance(t, torch.Tensor) else np.asarray(t)
        self.inits.append(numpy_helper.from_array(np.ascontiguousarray(a.astype(np.float32)), name))
        return name

    def const(self, values, dtype=np.int64) -> str:
        a = np.asarray(values, dtype)
        key = (a.dtype.str, a.shape, a.tobytes())
        if key not in self._consts:
            name = f"const_{len(self._consts)}"
            self.inits.append(numpy_helper.from_array(a, name))
            self._consts[key] = name
        return self._consts[key]


def _linear(g: _Builder, x: str, lin: torch.nn.Linear, prefix: str) -> str:
    """x · Wᵀ (+ b), the weight stored transposed ([in, out]) under the module's name."""
    y = g.op("MatMul", [x, g.weight(f"{prefix}.weight_t", lin.weight.t())], f"{prefix}.matmul")
    if lin.bias is not None:
        y = g.op("Add", [y, g.weight(f"{prefix}.bias", lin.bias)], f"{prefix}.out")
    return y


def _layer_norm(g: _Builder, x: str, ln: torch.nn.LayerNorm, prefix: str) -> str:
    if not np.isclose(ln.eps, LN_EPS):
        raise ValueError(f"{prefix}: LayerNorm eps {ln.eps} (the builder writes {LN_EPS})")
    return g.op("LayerNormalization", [x, g.weight(f"{prefix}.weight", ln.weight), g.weight(f"{prefix}.bias", ln.bias)],
                f"{prefix}.out", axis=-1, epsilon=LN_EPS)


def _moe(g: _Builder, x: str, moe, prefix: str, d_model: int) -> str:
    """Sparse top-k dispatch: router softmax, TopK, renormalised weights; then per expert, in
    index order, the tokens routed to it (NonZero) are gathered, run through fc1, exact Gelu and
    fc2, scaled by their weight for it, and added (ScatterND, reduction "add") into a zero
    [B·S, D] output."""
    flat = g.op("Reshape", [x, g.const([-1, d_model])], f"{prefix}.flat")
    probs = g.op("Softmax", [g.op("MatMul", [flat, g.weight(f"{prefix}.router.weight_t", moe.router.weight.t())],
                                  f"{prefix}.router")], f"{prefix}.probs", axis=-1)
    top_w, top_i = g.op("TopK", [probs, g.const([moe.top_k])], f"{prefix}.topk", n_out=2, axis=-1, largest=1, sorted=1)
    top_w = g.op("Div", [top_w, g.op("ReduceSum", [top_w, g.const([-1])], f"{prefix}.topk_sum", keepdims=1)],
                 f"{prefix}.gates")
    out = g.op("ConstantOfShape", [g.op("Shape", [flat], f"{prefix}.shape")], f"{prefix}.zero",
               value=numpy_helper.from_array(np.zeros(1, np.float32)))
    for e, expert in enumerate(moe.experts):
        p = f"{prefix}.experts.{e}"
        routed = g.op("Equal", [top_i, g.const(e)], f"{p}.routed")  # [T,k], at most one true per row
        weight = g.op("ReduceSum", [g.op("Mul", [g.op("Cast", [routed], f"{p}.routed_f", to=TensorProto.FLOAT), top_w],
                                         f"{p}.gate_k"), g.const([-1])], f"{p}.gate", keepdims=0)  # [T]
        count = g.op("ReduceSum", [g.op("Cast", [routed], f"{p}.routed_i", to=TensorProto.INT64), g.const([-1])],
                     f"{p}.count", keepdims=0)  # [T], 0 or 1
        rows = g.op("NonZero", [count], f"{p}.rows")  # [1,n]
        rows_flat = g.op("Squeeze", [rows, g.const([0])], f"{p}.rows_flat")  # [n]
        rows_idx = g.op("Transpose", [rows], f"{p}.rows_idx", perm=[1, 0])  # [n,1]
        xe = g.op("Gather", [flat, rows_flat], f"{p}.x", axis=0)
        h = g.op("Gelu", [_linear(g, xe, expert.fc1, f"{p}.fc1")], f"{p}.gelu", approximate="none")
        y = _linear(g, h, expert.fc2, f"{p}.fc2")
        w = g.op("Unsqueeze", [g.op("Gather", [weight, rows_flat], f"{p}.w", axis=0), g.const([1])], f"{p}.w_col")
        out = g.op("ScatterND", [out, rows_idx, g.op("Mul", [y, w], f"{p}.weighted")], f"{p}.sum", reduction="add")
    return g.op("Reshape", [out, g.op("Shape", [x], f"{prefix}.in_shape")], f"{prefix}.out")


def _moe_dense(g: _Builder, x: str, moe, prefix: str, d_model: int) -> str:
    """The same function with every expert on every token, as one batched MatMul per layer of
    the experts ([E, D, H] weights) and the unrouted experts weighted 0: fewer nodes, k/E of
    the expert FLOPs useful. Only for measuring against the sparse form (bench/moe_forms.py);
    the shipped graphs are sparse."""
    flat = g.op("Reshape", [x, g.const([-1, d_model])], f"{prefix}.flat")
    probs = g.op("Softmax", [g.op("MatMul", [flat, g.weight(f"{prefix}.router.weight_t", moe.router.weight.t())],
                                  f"{prefix}.router")], f"{prefix}.probs", axis=-1)
    top_w, top_i = g.op("TopK", [probs, g.const([moe.top_k])], f"{prefix}.topk", n_out=2, axis=-1, largest=1, sorted=1)
    top_w = g.op("Div", [top_w, g.op("ReduceSum", [top_w, g.const([-1])], f"{prefix}.topk_sum", keepdims=1)],
                 f"{prefix}.gates_k")
    zeros = g.op("Mul", [probs, g.const(0.0, np.float32)], f"{prefix}.zeros")
    gates = g.op("ScatterElements", [zeros, top_i, top_w], f"{prefix}.gates", axis=1)  # [T,E]
    ex = moe.experts
    w1 = g.weight(f"{prefix}.experts.fc1.weight_t", torch.stack([e.fc1.weight.t() for e in ex]))
    b1 = g.weight(f"{prefix}.experts.fc1.bias", torch.stack([e.fc1.bias for e in ex]).unsqueeze(1))
    w2 = g.weight(f"{prefix}.experts.fc2.weight_t", torch.stack([e.fc2.weight.t() for e in ex]))
    b2 = g.weight(f"{prefix}.experts.fc2.bias", torch.stack([e.fc2.bias for e in ex]).unsqueeze(1))
    x3 = g.op("Unsqueeze", [flat, g.const([0])], f"{prefix}.x3")  # [1,T,D]
    h = g.op("Gelu", [g.op("Add", [g.op("MatMul", [x3, w1], f"{prefix}.fc1"), b1], f"{prefix}.fc1_b")],
             f"{prefix}.gelu", approximate="none")  # [E,T,H]
    y = g.op("Add", [g.op("MatMul", [h, w2], f"{prefix}.fc2"), b2], f"{prefix}.fc2_b")  # [E,T,D]
    gt = g.op("Unsqueeze", [g.op("Transpose", [gates], f"{prefix}.gates_t", perm=[1, 0]), g.const([2])],
              f"{prefix}.gates_col")  # [E,T,1]
    out = g.op("ReduceSum", [g.op("Mul", [y, gt], f"{prefix}.weighted"), g.const([0])], f"{prefix}.sum", keepdims=0)
    return g.op("Reshape", [out, g.op("Shape", [x], f"{prefix}.in_shape")], f"{prefix}.out")


def build_planner_graph(planner: Planner, capacity: int | None = None, dense_moe: bool = False,
                        window: bool = True) -> onnx.ModelProto:
    """planner.onnx, form 2, with `planner`'s weights inside (contract: docs/ONNX_CONTRACT.md),
    with the attention window (`dap_train.export.window`); `window=False` keeps the mask's width
    fixed at the capacity, the form of graphs exported before it. `dense_moe` builds the dense
    expert evaluation instead, for measurement only."""
    moe_layer = _moe_dense if dense_moe else _moe
    cfg = planner.cfg
    cap = capacity if capacity is not None else planner.kv_capacity()
    L, nh, hd, d = cfg.n_layers, cfg.n_heads, cfg.head_dim, cfg.d_model
    V = planner.vocab.size
    g = _Builder()
    with torch.no_grad():
        x = None
        for ids, emb in zip(TOKEN_INPUTS, (planner.tok_emb, planner.step_emb, planner.slot_emb, planner.type_emb)):
            e = g.op("Gather", [g.weight(f"{ids.removesuffix('_ids')}_emb.weight", emb.weight), ids], f"{ids}.emb", axis=0)
            x = e if x is None else g.op("Add", [x, e], f"{ids}.sum")
        if planner.ego_mlp is not None:
            # x += [type == command] · fc2(gelu(fc1(ego_state))), per row.
            fc1, fc2 = planner.ego_mlp[0], planner.ego_mlp[2]
            e = g.op("Gelu", [_linear(g, EGO_INPUT, fc1, "ego_mlp.0")], "ego_mlp.gelu", approximate="none")
            e = g.op("Unsqueeze", [_linear(g, e, fc2, "ego_mlp.2"), g.const([1])], "ego_mlp.b1d")  # [B,1,D]
            at_cmd = g.op("Cast", [g.op("Equal", ["type_ids", g.const([0])], "ego.is_cmd")], "ego.is_cmd_f",
                          to=TensorProto.FLOAT)
            at_cmd = g.op("Unsqueeze", [at_cmd, g.const([2])], "ego.is_cmd_bs1")  # [B,S,1]
            x = g.op("Add", [x, g.op("Mul", [at_cmd, e], "ego.at_cmd")], "ego.sum")
        mask = g.op("Unsqueeze", ["attention_mask", g.const([1])], "attention_mask_4d")  # [B,1,S,CAP]
        heads = g.const([0, 0, nh, hd])
        for i, blk in enumerate(planner.blocks):
            p = f"blocks.{i}"
            h = _layer_norm(g, x, blk.ln1, f"{p}.ln1")
            qkv = _linear(g, h, blk.attn.qkv, f"{p}.attn.qkv")
            q, k, v = g.op("Split", [qkv, g.const([d, d, d])], f"{p}.attn.split", n_out=3, axis=-1)
            q, k, v = (g.op("Transpose", [g.op("Reshape", [t, heads], f"{p}.attn.{n}_heads")], f"{p}.attn.{n}_bhsd",
                            perm=[0, 2, 1, 3]) for n, t in (("q", q), ("k", k), ("v", v)))
            pk = g.op("TensorScatter", [f"past_key_{i}", k, "write_index"], f"present_key_{i}", axis=2, mode="linear")
            pv = g.op("TensorScatter", [f"past_value_{i}", v, "write_index"], f"present_value_{i}", axis=2, mode="linear")
            y = g.op("Attention", [q, pk, pv, mask], f"{p}.attn.y")  # [B,h,S,d], scale 1/sqrt(d)
            y = g.op("Reshape", [g.op("Transpose", [y], f"{p}.attn.y_bshd", perm=[0, 2, 1, 3]), g.const([0, 0, d])],
                     f"{p}.attn.y_bsd")
            x = g.op("Add", [x, _linear(g, y, blk.attn.proj, f"{p}.attn.proj")], f"{p}.resid1")
            x = g.op("Add", [x, moe_layer(g, _layer_norm(g, x, blk.ln2, f"{p}.ln2"), blk.moe, f"{p}.moe", d)],
                     f"{p}.resid2")
        x = _layer_norm(g, x, planner.ln_f, "ln_f")
        picked = g.op("Gather", [g.op("Reshape", [x, g.const([-1, d])], "ln_f.flat"), "logit_index"], "picked", axis=0)
        g.op("MatMul", [picked, g.weight("head.weight_t", planner.head.weight.t())], "logits")

    tok = lambda n: helper.make_tensor_value_info(n, TensorProto.INT64, [BATCH, SEQ])
    cache = lambda n: helper.make_tensor_value_info(n, TensorProto.FLOAT, [BATCH, nh, cap, hd])
    inputs = [tok(n) for n in TOKEN_INPUTS] + [
        helper.make_tensor_value_info("attention_mask", TensorProto.BOOL, [BATCH, SEQ, cap]),
        helper.make_tensor_value_info("write_index", TensorProto.INT64, [BATCH]),
        helper.make_tensor_value_info("logit_index", TensorProto.INT64, [N_LOGITS]),
    ] + [cache(n) for n in planner_inputs(L)[7:]]
    if planner.ego_mlp is not None:
        inputs.append(helper.make_tensor_value_info(EGO_INPUT, TensorProto.FLOAT, [BATCH, len(cfg.ego_features)]))
    outputs = [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [N_LOGITS, V])] + \
        [cache(n) for n in planner_outputs(L)[1:]]
    graph = helper.make_graph(g.nodes, "dap_planner_form2", inputs, outputs, initializer=g.inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], ir_version=IR_VERSION,
                              producer_name="dap_train.export.planner_graph", producer_version="2")
    helper.set_model_props(model, {"dap.form": "2", "dap.kv_capacity": str(cap)})
    return window_attention(model) if window else model


def save_planner_graph(planner: Planner, path, capacity: int | None = None) -> onnx.ModelProto:
    """Builds, checks (onnx.checker, full check with shape inference) and writes the graph."""
    model = build_planner_graph(planner, capacity)
    try:
        onnx.checker.check_model(model, full_check=True)
    except onnx.checker.ValidationError as e:
        raise ValueError(f"{path}: the built planner graph does not pass onnx.checker: {e}") from e
    onnx.save_model(model, str(path))
    return model
