"""ONNX export of the three graphs plus manifest.json (the contract: docs/ONNX_CONTRACT.md). The
BEV graphs go through torch.onnx (dynamo); the planner graph, form 2, is built node by node
(dap_train.export.planner_graph)."""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import onnx
import torch

from dap_train.config import ModelConfig
from dap_train.config import ego_state_manifest
from dap_train.export.planner_graph import planner_inputs, planner_outputs, save_planner_graph
from dap_train.model.layout import Layout
from dap_train.model.planner import Planner, count_parameters
from dap_train.model.vqvae import VQVAE, BevDecoderGraph, BevEncoderGraph

SCHEMA_VERSION = 2
OPSET = 18  # the BEV graphs; the planner graph is opset 24 (planner_graph.OPSET)
# The ego box of the training data (m): highway-env's Vehicle.LENGTH and WIDTH, which every
# episode's ego has (data/episode.py draws ego.LENGTH x ego.WIDTH and stores it in the shards).
EGO_LENGTH_M = 5.0
EGO_WIDTH_M = 2.0


def _sha256(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _export(module, args, path: Path, input_names, output_names, dynamic_shapes) -> None:
    """torch.onnx (dynamo) export to `path`. A file already there that holds the same graph (the
    same nodes and weights; only the exporter's per-node metadata, its source paths and module
    names, may differ) is left as it is, so that re-exporting unchanged weights keeps the file."""
    module.eval()
    prog = torch.onnx.export(module, args, dynamo=True, input_names=input_names,
                             output_names=output_names, dynamic_shapes=dynamic_shapes,
                             opset_version=OPSET, optimize=True, external_data=False)
    tmp = path.with_name(f".{path.name}.new")
    prog.save(str(tmp))
    if path.exists() and _same_graph(path, tmp):
        tmp.unlink()
    else:
        os.replace(tmp, path)


def _same_graph(a: Path, b: Path) -> bool:
    def bare(p: Path) -> bytes:
        m = onnx.load(str(p))
        for n in m.graph.node:
            del n.metadata_props[:]
        del m.metadata_props[:]
        m.producer_version = ""
        return m.graph.SerializeToString() + b"|" + m.SerializeToString()

    try:
        return bare(a) == bare(b)
    except Exception:  # noqa: BLE001 - an unreadable old file is simply replaced
        return False


def check_loads(path: Path) -> None:
    """ONNX Runtime (CPU) loads the graph with every graph optimisation, as the server does."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    try:
        ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    except Exception as e:  # noqa: BLE001 - ONNX Runtime raises its own exception types
        raise ValueError(f"{path}: ONNX Runtime cannot load the graph: {e}") from e


def write_planner(planner: Planner, out: Path) -> dict:
    """out/planner.onnx (form 2), checked; its manifest entry (`graphs.planner`)."""
    path = out / "planner.onnx"
    save_planner_graph(planner, path)
    check_loads(path)
    L = planner.cfg.n_layers
    return {"file": "planner.onnx", "sha256": _sha256(path), "inputs": planner_inputs(L, bool(planner.cfg.ego_features)),
            "outputs": planner_outputs(L)}


def manifest_v2(manifest: dict, planner: Planner, planner_entry: dict) -> dict:
    """A manifest rewritten for form 2: schema_version 2, `kv_capacity` after `codebook_size`,
    the new `graphs.planner`; every other field as it was, in its place."""
    out = {}
    for k, v in manifest.items():
        if k == "kv_capacity":
            continue
        out[k] = SCHEMA_VERSION if k == "schema_version" else v
        if k == "codebook_size":
            out["kv_capacity"] = planner.kv_capacity()
    if "kv_capacity" not in out:
        out["kv_capacity"] = planner.kv_capacity()
    out["graphs"] = {**manifest["graphs"], "planner": planner_entry}
    return out


def planner_flops_per_plan(cfg: ModelConfig) -> float:
    """Multiply-adds × 2 the model needs for one plan, active experts only, attention over the
    real context: the prefix once, then per step [A_{s-1}, Q block] and the V block. It counts
    what the model needs, not what the fixed-capacity calls execute (they also run a PAD per
    step and attend over the whole capacity under the mask)."""
    lay = Layout(cfg)
    d, L, V = cfg.d_model, cfg.n_layers, lay.vocab.size
    per_token = L * (2 * 4 * d * d + cfg.expert_top_k * 2 * 2 * d * cfg.d_expert + 2 * d * cfg.n_experts)
    flops = 0.0
    past = 0
    for s in range(1, cfg.horizon_steps + 1):
        for new, n_logits, kept in (((lay.prefix_len() if s == 1 else 1) + lay.M, lay.M, -lay.M), (lay.M, 1, 0)):
            ctx = past + new  # upper bound per token; attention is 2·2·d per attended key
            flops += new * per_token + L * 2 * 2 * d * new * ctx + n_logits * 2 * d * V
            past += new + kept
    return flops


def encoder_flops(cfg: ModelConfig, vq: VQVAE) -> float:
    flops = 0.0
    h, w = cfg.raster.height, cfg.raster.width
    for m in vq.encoder.net:
        if isinstance(m, torch.nn.Conv2d):
            h = (h + 2 * m.padding[0] - m.kernel_size[0]) // m.stride[0] + 1
            w = (w + 2 * m.padding[1] - m.kernel_size[1]) // m.stride[1] + 1
            flops += 2 * m.in_channels * m.out_channels * m.kernel_size[0] * m.kernel_size[1] * h * w
    flops += 2 * cfg.bev_tokens * cfg.code_dim * cfg.codebook_size  # nearest-code search
    return flops * cfg.history_steps


def export_model(cfg: ModelConfig, vq: VQVAE, planner: Planner, out: Path, extra: dict | None = None,
                 int8: str | None = None, int8_scenes: list[Path] | None = None) -> dict:
    """Writes the three graphs and manifest.json into `out`. With `int8` also the int8 planner
    (`planner.int8.onnx`, `graphs.planner_int8` and `quantization`; dap_train.export.quantize),
    calibrated on the scenes of `int8_scenes` (parity.json files; default the committed fixture
    scenes): `int8` names the MatMuls kept fp32 (an exclusion set, e.g. "router"), or "auto" to
    choose them by measurement."""
    cfg.validate()
    out.mkdir(parents=True, exist_ok=True)
    vq.eval()
    planner.eval()
    lay = Layout(cfg)
    r = cfg.raster
    dyn = torch.export.Dim.DYNAMIC
    bev = torch.rand(2, r.num_channels, r.height, r.width)
    _export(BevEncoderGraph(vq), (bev,), out / "bev_encoder.onnx", ["bev"], ["tokens"], ({0: dyn},))
    toks = torch.randint(0, cfg.codebook_size, (2, cfg.bev_tokens))
    _export(BevDecoderGraph(vq), (toks,), out / "bev_decoder.onnx", ["tokens"], ["bev"], ({0: dyn},))
    planner_entry = write_planner(planner, out)

    params = count_parameters(planner) + count_parameters(vq)
    a = cfg.actions
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "name": cfg.name,
        "version": cfg.version,
        "history_steps": cfg.history_steps,
        "horizon_steps": cfg.horizon_steps,
        "dt_s": cfg.dt_s,
        "bev_tokens_per_step": cfg.bev_tokens,
        # The latent grid [rows, columns] the M tokens tile, row-major (for training tools; the
        # server reads M only).
        **({"bev_grid": list(cfg.latent_hw)} if cfg.vq_strides else {}),
        "codebook_size": cfg.codebook_size,
        "kv_capacity": planner.kv_capacity(),
        "raster": {"channels": list(r.channels), "height": r.height, "width": r.width,
                   "meters_per_pixel": r.meters_per_pixel, "ego_row": r.ego_row, "ego_col": r.ego_col,
                   "orientation": r.orientation, "lane_centre_channel": "lane_centerline",
                   # The ego box of the training data (the server's default PlanRequest.ego_size).
                   "ego_length_m": EGO_LENGTH_M, "ego_width_m": EGO_WIDTH_M},
        "vocab": lay.vocab.to_manifest(),
        "actions": {"kappa_edges": a.kappa_edges(), "kappa_centers": a.kappa_centers(),
                    "accel_centers": a.accel_centers(), "accel_min": a.accel_min,
                    "accel_step": a.accel_step, "eps_speed": a.eps_speed},
        # How a greedy plan picks its action tokens (config.ModelConfig.action_decode).
        "decoding": {"action": cfg.action_decode},
        **({"ego_state": ego_state_manifest(cfg.ego_features)} if cfg.ego_features else {}),
        "model": {"n_layers": cfg.n_layers, "n_heads": cfg.n_heads, "d_model": cfg.d_model,
                  "head_dim": cfg.head_dim, "n_experts": cfg.n_experts, "expert_top_k": cfg.expert_top_k,
                  "d_expert": cfg.d_expert, "parameters": params,
                  "flops_per_plan": planner_flops_per_plan(cfg) + encoder_flops(cfg, vq)},
        "graphs": {
            "bev_encoder": {"file": "bev_encoder.onnx", "sha256": _sha256(out / "bev_encoder.onnx"),
                            "inputs": ["bev"], "outputs": ["tokens"]},
            "bev_decoder": {"file": "bev_decoder.onnx", "sha256": _sha256(out / "bev_decoder.onnx"),
                            "inputs": ["tokens"], "outputs": ["bev"]},
            "planner": planner_entry,
        },
    }
    if extra:
        manifest.update(extra)
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    if int8 is not None:
        from dap_train.export.quantize import add_int8

        add_int8(out, int8_scenes, exclusion=None if int8 == "auto" else int8)
        manifest = json.loads((out / "manifest.json").read_text())
    return manifest
