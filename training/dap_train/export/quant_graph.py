"""The planner graph's weight-bearing MatMuls, as the int8 export sees them: which they are
(kind and layer), which an exclusion set keeps fp32, how many came out quantized, and the
expert MatMuls reshaped to 3-D so that ONNX Runtime gives them integer kernels
(`export.quantize`)."""
from __future__ import annotations

import re

import numpy as np
import onnx

# The weight-bearing MatMuls of a form-2 planner graph, by the value each one writes
# (dap_train.export.planner_graph): kind and layer (None: the output head).
_KINDS = [(re.compile(r"^blocks\.(\d+)\.attn\.qkv\.matmul$"), "attn.qkv"),
          (re.compile(r"^blocks\.(\d+)\.attn\.proj\.matmul$"), "attn.proj"),
          (re.compile(r"^blocks\.(\d+)\.moe\.router$"), "moe.router"),
          (re.compile(r"^blocks\.(\d+)\.moe\.experts\.\d+\.fc1\.matmul$"), "moe.fc1"),
          (re.compile(r"^blocks\.(\d+)\.moe\.experts\.\d+\.fc2\.matmul$"), "moe.fc2"),
          (re.compile(r"^(logits)$"), "head"),
          # The ego-state MLP at the command position: one row per call, always kept fp32.
          (re.compile(r"^(ego)_mlp\.\d\.matmul$"), "ego")]
ALWAYS_FP32 = ("ego",)


def weight_matmuls(model: onnx.ModelProto) -> list[dict]:
    """Every MatMul of the graph whose second input is a weight, with its kind, layer and weight
    size. A MatMul the builder did not write (unknown output name) is an error."""
    inits = {i.name: i for i in model.graph.initializer}
    out = []
    for n in model.graph.node:
        if n.op_type != "MatMul" or n.input[1] not in inits:
            continue
        for pat, kind in _KINDS:
            m = pat.match(n.output[0])
            if m:
                layer = None if kind in ("head", "ego") else int(m.group(1))
                out.append({"node": n.name, "kind": kind, "layer": layer,
                            "weights": int(np.prod(inits[n.input[1]].dims))})
                break
        else:
            raise ValueError(f"MatMul {n.name} ({n.output[0]}) is not one of the planner's weight MatMuls")
    return out


# Exclusion sets are names of parts joined by "+": the union of the parts' MatMuls is kept fp32.
PARTS = {"router": ("moe.router",), "qkv": ("attn.qkv",), "proj": ("attn.proj",), "attention": ("attn.qkv", "attn.proj"),
          "experts": ("moe.fc1", "moe.fc2"), "head": ("head",)}
# The candidates measured, roughly from the fewest fp32 weights up.
EXCLUSIONS = ["none", "router", "proj", "head", "router+proj", "router+head", "router+proj+head", "attention",
              "router+attention", "layer0", "router+attention+head", "router+layer0", "router+layer0+head"]


def _part(name: str, n_layers: int):
    if name in PARTS:
        kinds = PARTS[name]
        return lambda m: m["kind"] in kinds
    if name.startswith("layer") and name[5:].isdigit() and int(name[5:]) < n_layers:
        i = int(name[5:])
        return lambda m: m["layer"] == i
    raise ValueError(f"unknown part {name!r} of an exclusion set: one of {', '.join(PARTS)}, "
                     f"layer0 … layer{n_layers - 1}, or none")


def excluded_nodes(model: onnx.ModelProto, name: str, n_layers: int) -> list[str]:
    """The weight MatMuls the exclusion set `name` keeps fp32 ("none", or parts joined by "+"),
    and those always kept (ALWAYS_FP32: the ego-state MLP)."""
    preds = [] if name == "none" else [_part(p, n_layers) for p in name.split("+")]
    return [m["node"] for m in weight_matmuls(model) if m["kind"] in ALWAYS_FP32 or any(p(m) for p in preds)]


def experts_3d(model: onnx.ModelProto) -> onnx.ModelProto:
    """A copy of the graph with each expert's fc1 and fc2 on [1, n, D] instead of [n, D]
    (Unsqueeze before the MatMul, Squeeze after its bias Add): the same function. On 2-D inputs
    ONNX Runtime first fuses MatMul + Add into a float Gemm, which leaves the weights' and rows'
    DequantizeLinear in front of it (the weights dequantized at every call); on 3-D inputs the
    QDQ MatMul becomes an integer MatMul (MatMulIntegerToFloat) like every other one."""
    m = onnx.ModelProto()
    m.CopyFrom(model)
    g = m.graph
    consumers: dict[str, list] = {}
    for n in g.node:
        for i in n.input:
            consumers.setdefault(i, []).append(n)
    experts = {x["node"] for x in weight_matmuls(m) if x["kind"] in ("moe.fc1", "moe.fc2")}
    axes = "experts_3d_axes"
    g.initializer.append(onnx.numpy_helper.from_array(np.array([0], np.int64), axes))
    nodes = []
    biases = {}
    for n in g.node:
        if n.name in experts:
            (add,) = consumers[n.output[0]]
            if add.op_type != "Add":
                raise ValueError(f"{n.name}: expected its bias Add, found {add.op_type}")
            x = n.input[0]
            nodes.append(onnx.helper.make_node("Unsqueeze", [x, axes], [f"{x}.3d"], name=f"{n.name}.unsqueeze"))
            n.input[0] = f"{x}.3d"
            biases[add.name] = add.output[0]
            add.output[0] = f"{add.output[0]}.3d"
            nodes.append(n)
        elif n.name in biases:
            nodes.append(n)
            nodes.append(onnx.helper.make_node("Squeeze", [n.output[0], axes], [biases[n.name]], name=f"{n.name}.squeeze"))
        else:
            nodes.append(n)
    if len(biases) != len(experts):
        raise ValueError("an expert MatMul's bias Add does not follow it")
    del g.node[:]
    g.node.extend(nodes)
    return m


def quantized_matmuls(model: onnx.ModelProto) -> int:
    """MatMuls whose weight comes through a DequantizeLinear (the QDQ form of an int8 MatMul)."""
    prod = {o: n for n in model.graph.node for o in n.output}
    return sum(1 for n in model.graph.node if n.op_type == "MatMul" and n.input[1] in prod
               and prod[n.input[1]].op_type == "DequantizeLinear")
