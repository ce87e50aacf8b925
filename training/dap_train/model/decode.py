"""Reference decoder: exactly 2T planner calls with a KV cache, batched over rows that share
the layout. The same loop runs on PyTorch or on the exported graphs in ONNX Runtime, so the
two can be compared token for token and logit for logit."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dap_train.config import ACTION_DECODE_RULES
from dap_train.model.action_tokens import ActionTokenizer
from dap_train.model.layout import Layout, Tokens
from dap_train.model.planner import Planner, block_mask
from dap_train.model.vocab import TYPE_ACTION, TYPE_BEV, TYPE_COMMAND, TYPE_QUERY


@dataclass
class Scene:
    command: int  # DrivingCommand value, 0 … 3
    poses: np.ndarray  # [H,3] x, y, yaw in the ego frame at t = 0, oldest first
    speeds: np.ndarray  # [H]
    bev: np.ndarray  # [H,C,H,W] uint8


@dataclass
class Decoded:
    bev_tokens: np.ndarray  # [T,M] codebook indices
    action_tokens: np.ndarray  # [T]
    bev_logits: np.ndarray  # [T,M,K] over the BEV range
    action_logits: np.ndarray  # [T,A] over the action range
    min_margin: float  # smallest top-2 logit gap over all sampled positions


class TorchBackend:
    def __init__(self, planner: Planner):
        self.planner = planner.eval()

    @torch.no_grad()
    def run(self, ids, steps, slots, types, mask, pk, pv, logit_index):
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a))
        logits, k, v, _ = self.planner(t(ids), t(steps), t(slots), t(types), t(mask), t(pk), t(pv), t(logit_index))
        return logits.numpy(), k.numpy(), v.numpy()


class OrtBackend:
    def __init__(self, path: str):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        self.sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])

    def run(self, ids, steps, slots, types, mask, pk, pv, logit_index):
        out = self.sess.run(None, {
            "input_ids": ids, "step_ids": steps, "slot_ids": slots, "type_ids": types,
            "attention_mask": mask, "past_key": pk, "past_value": pv, "logit_index": logit_index})
        return out[0], out[1], out[2]


def encode_scene_codes(vq, scenes: list[Scene]) -> np.ndarray:
    """[B,H,M] BEV codes of every history raster."""
    bev = np.stack([s.bev for s in scenes]).astype(np.float32) / 255.0
    b, h = bev.shape[:2]
    with torch.no_grad():
        codes = vq.encode(torch.from_numpy(bev.reshape(b * h, *bev.shape[2:])))
    return codes.numpy().reshape(b, h, -1)


def _margin(logits: np.ndarray) -> float:
    top2 = np.sort(logits, axis=-1)[..., -2:]
    return float((top2[..., 1] - top2[..., 0]).min())


def decode(backend, layout: Layout, tok: ActionTokenizer, scenes: list[Scene], codes: np.ndarray,
           forced: list[tuple[np.ndarray, np.ndarray]] | None = None,
           action_rule: str | None = None) -> list[Decoded]:
    """Greedy decode of a batch; with `forced` = [(bev_tokens [T,M], action_tokens [T])] per row,
    teacher-forced instead (the logits are those along the given tokens). BEV codes are the argmax;
    action tokens follow `action_rule` (default: the configuration's `action_decode`), "argmax" or
    "expected" (ActionTokenizer.expected_tokens). `min_margin` is the smallest top-2 logit gap of
    the argmax picks and margin of the expected ones: under 1e-3, another backend's rounding may
    legitimately pick another token."""
    cfg, voc = layout.cfg, layout.vocab
    rule = action_rule or cfg.action_decode
    if rule not in ACTION_DECODE_RULES:
        raise ValueError(f"action_rule must be one of {ACTION_DECODE_RULES}, got {rule!r}")
    B, T, M = len(scenes), layout.T, layout.M
    L, nh, hd = cfg.n_layers, cfg.n_heads, cfg.head_dim
    pk = np.zeros((L, B, nh, 0, hd), np.float32)
    pv = pk.copy()
    # Every row has the same layout, so the type/step sequence of the whole cache is shared.
    hist_types: list[int] = []
    hist_steps: list[int] = []
    prev_actions: list[Tokens] = [Tokens() for _ in range(B)]
    for b, s in enumerate(scenes):
        hist_actions = tok.tokenize_history(s.poses.tolist())
        prev_actions[b] = layout.prefix(s.command, codes[b].tolist(), hist_actions)
    out_bev = np.zeros((B, T, M), np.int64)
    out_act = np.zeros((B, T), np.int64)
    log_bev = np.zeros((B, T, M, voc.n_codes), np.float32)
    log_act = np.zeros((B, T, voc.n_actions), np.float32)
    margin = np.full(B, np.inf)

    def call(rows: list[Tokens], n_logits: int):
        types = hist_types + rows[0].types
        steps = hist_steps + rows[0].steps
        past = len(hist_types)
        mask = block_mask(types, steps, past).numpy()
        s = len(rows[0])
        arr = lambda f: np.array([getattr(r, f) for r in rows], np.int64)
        li = np.tile(np.arange(s - n_logits, s, dtype=np.int64), (B, 1))
        logits, k, v = backend.run(arr("ids"), arr("steps"), arr("slots"), arr("types"),
                                   np.broadcast_to(mask, (B, *mask.shape)).copy(), pk, pv, li)
        return logits, k, v, types, steps

    for s in range(1, T + 1):
        # (a) [A_{s-1}, Q block] (step 1: [prefix, Q block]) → V_s, in parallel.
        rows = [prev_actions[b] + layout.query_block(s) for b in range(B)]
        logits, k, v, types, steps = call(rows, M)
        keep = len(types) - M  # drop the Q positions from the cache
        pk, pv = k[:, :, :, :keep], v[:, :, :, :keep]
        hist_types, hist_steps = types[:keep], steps[:keep]
        bl = logits[:, :, voc.bev_start: voc.bev_start + voc.n_codes]
        log_bev[:, s - 1] = bl
        codes_s = bl.argmax(-1) if forced is None else np.stack([f[0][s - 1] for f in forced])
        out_bev[:, s - 1] = codes_s
        for b in range(B):
            margin[b] = min(margin[b], _margin(bl[b]))
        # (b) [V_s] → A_s.
        rows = [layout.bev_block(s, codes_s[b].tolist()) for b in range(B)]
        logits, k, v, types, steps = call(rows, 1)
        pk, pv = k, v
        hist_types, hist_steps = types, steps
        al = logits[:, 0, voc.action_start: voc.action_start + voc.n_actions]
        log_act[:, s - 1] = al
        if forced is not None:
            acts = np.array([f[1][s - 1] for f in forced])
        elif rule == "expected":
            acts, act_margin = tok.expected_tokens(al)
        else:
            acts = al.argmax(-1)
        out_act[:, s - 1] = acts
        for b in range(B):
            m = act_margin[b] if forced is None and rule == "expected" else _margin(al[b])
            margin[b] = min(margin[b], m)
            prev_actions[b] = layout.action(s, int(acts[b]))
    return [Decoded(out_bev[b], out_act[b], log_bev[b], log_act[b], float(margin[b])) for b in range(B)]


def full_sequence(layout: Layout, prefix: Tokens, bev: np.ndarray, act: np.ndarray) -> Tokens:
    """The training-shaped sequence [prefix, Q_1, V_1, A_1, …, Q_T, V_T, A_T]."""
    seq = prefix
    for s in range(1, layout.T + 1):
        seq = seq + layout.query_block(s) + layout.bev_block(s, bev[s - 1].tolist()) + layout.action(s, int(act[s - 1]))
    return seq


__all__ = ["Scene", "Decoded", "TorchBackend", "OrtBackend", "decode", "encode_scene_codes",
           "full_sequence", "TYPE_ACTION", "TYPE_BEV", "TYPE_COMMAND", "TYPE_QUERY"]
