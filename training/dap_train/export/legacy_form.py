"""The planner graph's earlier form (manifest schema_version 1), kept only to compare the two
forms (bench/graph_forms.py) and to read the weights back out of a form-1 graph
(dap_train.export.reform): `torch.onnx.export(..., dynamo=True)` of `Planner.forward`, whose
cache is the concatenation of past and new ([L,B,h,P,d], P growing call by call), with dense
MoE layers, and the decode loop that form was called with: exactly 2T calls, the Q block cut
from the cache after each call (a). Nothing in serving or training uses it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from dap_train.config import ACTION_DECODE_RULES, ModelConfig
from dap_train.model.action_tokens import ActionTokenizer
from dap_train.model.decode import Decoded, Scene, _margin
from dap_train.model.layout import Layout, Tokens
from dap_train.model.planner import Planner, block_mask

OPSET = 18
INPUTS = ["input_ids", "step_ids", "slot_ids", "type_ids", "attention_mask", "past_key", "past_value", "logit_index"]
OUTPUTS = ["logits", "present_key", "present_value"]


class PlannerGraph(nn.Module):
    """Export wrapper with form 1's inputs and outputs."""

    def __init__(self, planner: Planner):
        super().__init__()
        self.planner = planner

    def forward(self, input_ids, step_ids, slot_ids, type_ids, attention_mask, past_key, past_value, logit_index):
        logits, pk, pv, _ = self.planner(input_ids, step_ids, slot_ids, type_ids, attention_mask,
                                         past_key, past_value, logit_index)
        return logits, pk, pv


def example_inputs(cfg: ModelConfig):
    """Form-1 inputs of a small call: B = 2 rows, P = 5 cached and S = 3 new positions."""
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


def export_planner(planner: Planner, path: Path) -> None:
    """planner.onnx in form 1 (opset 18, dynamic batch, new, past and logit axes)."""
    planner.eval()
    dyn = torch.export.Dim.DYNAMIC
    bs = {0: dyn, 1: dyn}
    kv = {1: dyn, 3: dyn}
    prog = torch.onnx.export(PlannerGraph(planner).eval(), example_inputs(planner.cfg), dynamo=True, input_names=INPUTS,
                             output_names=OUTPUTS, dynamic_shapes=(bs, bs, bs, bs, {0: dyn, 1: dyn, 2: dyn}, kv, kv, bs),
                             opset_version=OPSET, optimize=True, external_data=False)
    prog.save(str(path))


class LegacyOrtBackend:
    """A form-1 planner.onnx in ONNX Runtime (CPU)."""

    def __init__(self, path: str, threads: int = 1):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            self.sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        except Exception as e:  # noqa: BLE001 - ONNX Runtime raises its own exception types
            raise ValueError(f"{path}: ONNX Runtime cannot load the planner graph: {e}") from e
        names = [i.name for i in self.sess.get_inputs()]
        if names != INPUTS:
            raise ValueError(f"{path}: not a form-1 planner graph (inputs {names})")

    def run(self, ids, steps, slots, types, mask, pk, pv, logit_index):
        out = self.sess.run(None, {
            "input_ids": ids, "step_ids": steps, "slot_ids": slots, "type_ids": types,
            "attention_mask": mask, "past_key": pk, "past_value": pv, "logit_index": logit_index})
        return out[0], out[1], out[2]


class LegacyTorchBackend:
    """`Planner.forward` with the concatenated cache, the PyTorch function of form 1."""

    def __init__(self, planner: Planner):
        self.planner = planner.eval()

    @torch.no_grad()
    def run(self, ids, steps, slots, types, mask, pk, pv, logit_index):
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a))
        logits, k, v, _ = self.planner(t(ids), t(steps), t(slots), t(types), t(mask), t(pk), t(pv), t(logit_index))
        return logits.numpy(), k.numpy(), v.numpy()


def legacy_decode(backend, layout: Layout, tok: ActionTokenizer, scenes: list[Scene], codes: np.ndarray,
                  action_rule: str | None = None) -> list[Decoded]:
    """Greedy decode in form 1's loop: exactly 2T calls; call (a) of step 1 carries the whole
    prefix, the Q block is cut from the returned cache after each call (a)."""
    cfg, voc = layout.cfg, layout.vocab
    rule = action_rule or cfg.action_decode
    if rule not in ACTION_DECODE_RULES:
        raise ValueError(f"action_rule must be one of {ACTION_DECODE_RULES}, got {rule!r}")
    B, T, M = len(scenes), layout.T, layout.M
    L, nh, hd = cfg.n_layers, cfg.n_heads, cfg.head_dim
    pk = np.zeros((L, B, nh, 0, hd), np.float32)
    pv = pk.copy()
    hist_types: list[int] = []
    hist_steps: list[int] = []
    prev = [layout.prefix(s.command, codes[b].tolist(), tok.tokenize_history(s.poses.tolist()))
            for b, s in enumerate(scenes)]
    out_bev = np.zeros((B, T, M), np.int64)
    out_act = np.zeros((B, T), np.int64)
    log_bev = np.zeros((B, T, M, voc.n_codes), np.float32)
    log_act = np.zeros((B, T, voc.n_actions), np.float32)
    margin = np.full(B, np.inf)

    def call(rows: list[Tokens], n_logits: int):
        types = hist_types + rows[0].types
        steps = hist_steps + rows[0].steps
        mask = block_mask(types, steps, len(hist_types)).numpy()
        s = len(rows[0])
        arr = lambda f: np.array([getattr(r, f) for r in rows], np.int64)
        li = np.tile(np.arange(s - n_logits, s, dtype=np.int64), (B, 1))
        logits, k, v = backend.run(arr("ids"), arr("steps"), arr("slots"), arr("types"),
                                   np.broadcast_to(mask, (B, *mask.shape)).copy(), pk, pv, li)
        return logits, k, v, types, steps

    for s in range(1, T + 1):
        logits, k, v, types, steps = call([prev[b] + layout.query_block(s) for b in range(B)], M)
        keep = len(types) - M
        pk, pv = k[:, :, :, :keep], v[:, :, :, :keep]
        hist_types, hist_steps = types[:keep], steps[:keep]
        bl = logits[:, :, voc.bev_start: voc.bev_start + voc.n_codes]
        log_bev[:, s - 1] = bl
        codes_s = bl.argmax(-1)
        out_bev[:, s - 1] = codes_s
        for b in range(B):
            margin[b] = min(margin[b], _margin(bl[b]))
        logits, pk, pv, hist_types, hist_steps = call([layout.bev_block(s, codes_s[b].tolist()) for b in range(B)], 1)
        al = logits[:, 0, voc.action_start: voc.action_start + voc.n_actions]
        log_act[:, s - 1] = al
        if rule == "expected":
            acts, act_margin = tok.expected_tokens(al)
        else:
            acts, act_margin = al.argmax(-1), [_margin(al[b]) for b in range(B)]
        out_act[:, s - 1] = acts
        for b in range(B):
            margin[b] = min(margin[b], act_margin[b])
            prev[b] = layout.action(s, int(acts[b]))
    return [Decoded(out_bev[b], out_act[b], log_bev[b], log_act[b], float(margin[b])) for b in range(B)]
