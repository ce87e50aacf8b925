"""ONNX export of the three graphs plus manifest.json (the contract: docs/ONNX_CONTRACT.md)."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch

from dap_train.config import ModelConfig
from dap_train.model.layout import Layout
from dap_train.model.planner import Planner, PlannerGraph, block_mask, count_parameters
from dap_train.model.vqvae import VQVAE, BevDecoderGraph, BevEncoderGraph

SCHEMA_VERSION = 1
OPSET = 18

PLANNER_INPUTS = ["input_ids", "step_ids", "slot_ids", "type_ids", "attention_mask", "past_key", "past_value", "logit_index"]
PLANNER_OUTPUTS = ["logits", "present_key", "present_value"]


def _sha256(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _export(module, args, path: Path, input_names, output_names, dynamic_shapes) -> None:
    module.eval()
    prog = torch.onnx.export(module, args, dynamo=True, input_names=input_names,
                             output_names=output_names, dynamic_shapes=dynamic_shapes,
                             opset_version=OPSET, optimize=True, external_data=False)
    prog.save(str(path))


def _planner_example(cfg: ModelConfig, planner: Planner):
    B, P, S = 2, 5, 3
    lay = Layout(cfg)
    types = [1] * (P + S)
    steps = [0] * (P + S)
    mask = block_mask(types, steps, P).unsqueeze(0).expand(B, -1, -1).contiguous()
    ids = torch.full((B, S), lay.vocab.bev(0), dtype=torch.int64)
    z = torch.zeros(B, S, dtype=torch.int64)
    pk = torch.randn(cfg.n_layers, B, cfg.n_heads, P, cfg.head_dim)
    li = torch.tensor([[S - 2, S - 1]] * B, dtype=torch.int64)
    return (ids, z, z.clone(), z + 1, mask, pk, pk.clone(), li)


def planner_flops_per_plan(cfg: ModelConfig) -> float:
    """Multiply-adds × 2 the model needs for one plan: 2T calls, active experts only."""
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


def export_model(cfg: ModelConfig, vq: VQVAE, planner: Planner, out: Path, extra: dict | None = None) -> dict:
    cfg.validate()
    out.mkdir(parents=True, exist_ok=True)
    vq.eval()
    planner.eval()
    lay = Layout(cfg)
    r = cfg.raster
    # Dynamic axes: batch, sequence, past and the number of logit positions; the exporter
    # derives the mask's last axis (past + seq) itself.
    dyn = torch.export.Dim.DYNAMIC
    batch = seq = past = nlog = dyn

    bev = torch.rand(2, r.num_channels, r.height, r.width)
    _export(BevEncoderGraph(vq), (bev,), out / "bev_encoder.onnx", ["bev"], ["tokens"], ({0: batch},))
    toks = torch.randint(0, cfg.codebook_size, (2, cfg.bev_tokens))
    _export(BevDecoderGraph(vq), (toks,), out / "bev_decoder.onnx", ["tokens"], ["bev"], ({0: batch},))
    ex = _planner_example(cfg, planner)
    bs = {0: batch, 1: seq}
    kv = {1: batch, 3: past}
    _export(PlannerGraph(planner), ex, out / "planner.onnx", PLANNER_INPUTS, PLANNER_OUTPUTS,
            (bs, bs, bs, bs, {0: batch, 1: seq, 2: dyn}, kv, kv, {0: batch, 1: nlog}))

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
        "codebook_size": cfg.codebook_size,
        "raster": {"channels": list(r.channels), "height": r.height, "width": r.width,
                   "meters_per_pixel": r.meters_per_pixel, "ego_row": r.ego_row, "ego_col": r.ego_col,
                   "orientation": r.orientation, "lane_centre_channel": "lane_centerline"},
        "vocab": lay.vocab.to_manifest(),
        "actions": {"kappa_edges": a.kappa_edges(), "kappa_centers": a.kappa_centers(),
                    "accel_centers": a.accel_centers(), "accel_min": a.accel_min,
                    "accel_step": a.accel_step, "eps_speed": a.eps_speed},
        # How a greedy plan picks its action tokens (config.ModelConfig.action_decode).
        "decoding": {"action": cfg.action_decode},
        "model": {"n_layers": cfg.n_layers, "n_heads": cfg.n_heads, "d_model": cfg.d_model,
                  "head_dim": cfg.head_dim, "n_experts": cfg.n_experts, "expert_top_k": cfg.expert_top_k,
                  "d_expert": cfg.d_expert, "parameters": params,
                  "flops_per_plan": planner_flops_per_plan(cfg) + encoder_flops(cfg, vq)},
        "graphs": {
            "bev_encoder": {"file": "bev_encoder.onnx", "sha256": _sha256(out / "bev_encoder.onnx"),
                            "inputs": ["bev"], "outputs": ["tokens"]},
            "bev_decoder": {"file": "bev_decoder.onnx", "sha256": _sha256(out / "bev_decoder.onnx"),
                            "inputs": ["tokens"], "outputs": ["bev"]},
            "planner": {"file": "planner.onnx", "sha256": _sha256(out / "planner.onnx"),
                        "inputs": PLANNER_INPUTS, "outputs": PLANNER_OUTPUTS},
        },
    }
    if extra:
        manifest.update(extra)
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest
