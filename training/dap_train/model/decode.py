"""Reference decoder: the call layout of the planner graph (docs/DECODING.md), H prefill calls
and then two calls per future step, each with S = M + 1 new positions per row, into a
fixed-capacity KV cache; rows are batched in lockstep. The same loop runs on PyTorch
(`TorchBackend`, `Planner.forward_capacity`) or on the exported graph in ONNX Runtime
(`OrtBackend`), so the two can be compared token for token and logit for logit."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from dap_train.config import ACTION_DECODE_RULES, ego_state_values
from dap_train.model.action_tokens import ActionTokenizer
from dap_train.model.layout import Layout, Tokens
from dap_train.export.planner_graph import planner_inputs
from dap_train.model.planner import Planner, capacity_mask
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
    """`Planner.forward_capacity` (the PyTorch reference of the graph). `run` leaves the given
    cache arrays as they are and returns new ones."""

    def __init__(self, planner: Planner):
        self.planner = planner.eval()
        self.capacity = planner.kv_capacity()

    def new_cache(self, batch: int) -> Cache:
        c = self.planner.cfg
        return new_cache(c.n_layers, batch, c.n_heads, self.capacity, c.head_dim)

    @torch.no_grad()
    def run(self, ids, steps, slots, types, mask, write_index, logit_index, cache: Cache, ego_state=None):
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a))
        keys, values = cache
        logits, k, v = self.planner.forward_capacity(
            t(ids), t(steps), t(slots), t(types), t(mask), t(write_index),
            [t(a) for a in keys], [t(a) for a in values], t(logit_index),
            ego_state=None if ego_state is None else t(ego_state))
        return logits.numpy(), ([a.numpy() for a in k], [a.numpy() for a in v])


class OrtBackend:
    """planner.onnx (form 2) in ONNX Runtime on the CPU. As the server does, each present output
    is bound to the buffer of its past input, so `run` updates the given cache arrays in place
    (and returns them)."""

    def __init__(self, path: str, threads: int = 1):
        import onnxruntime as ort

        self._ort = ort
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            self.sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        except Exception as e:  # noqa: BLE001 - ONNX Runtime raises its own exception types
            raise ValueError(f"{path}: ONNX Runtime cannot load the planner graph: {e}") from e
        names = [i.name for i in self.sess.get_inputs()]
        self.ego_state = bool(names) and names[-1] == "ego_state"
        self.n_layers = (len(names) - 7 - self.ego_state) // 2
        if self.n_layers < 1 or names != planner_inputs(self.n_layers, self.ego_state):
            raise ValueError(f"{path}: not a form-2 planner graph (inputs {names})")
        shape = self.sess.get_inputs()[7].shape  # [batch, h, CAP, d]
        self.heads, self.capacity, self.head_dim = (int(v) for v in shape[1:])
        # The attention window (dap_train.export.window): the mask's width is a named, dynamic
        # axis, and a call may pass only the columns up to its rows' last new position.
        self.kv_window = not isinstance(self.sess.get_inputs()[4].shape[2], int)
        self.path = path

    def new_cache(self, batch: int) -> Cache:
        return new_cache(self.n_layers, batch, self.heads, self.capacity, self.head_dim)

    def run(self, ids, steps, slots, types, mask, write_index, logit_index, cache: Cache, ego_state=None):
        keys, values = cache
        io = self.sess.io_binding()
        for name, a in zip(("input_ids", "step_ids", "slot_ids", "type_ids", "attention_mask", "write_index",
                            "logit_index"), (ids, steps, slots, types, mask, write_index, logit_index)):
            io.bind_cpu_input(name, np.ascontiguousarray(a))
        if self.ego_state:
            if ego_state is None:
                raise ValueError(f"{self.path}: this planner graph takes ego_state")
            io.bind_cpu_input("ego_state", np.ascontiguousarray(ego_state, np.float32))
        io.bind_output("logits")  # first: the outputs come back in the order they are bound
        for i in range(self.n_layers):
            for kind, arr in (("key", keys[i]), ("value", values[i])):
                if not (arr.flags.c_contiguous and arr.flags.writeable and arr.dtype == np.float32):
                    raise ValueError(f"{self.path}: cache {kind} {i} must be a writeable C-contiguous float32 array")
                v = self._ort.OrtValue.ortvalue_from_numpy(arr)
                io.bind_ortvalue_input(f"past_{kind}_{i}", v)
                io.bind_ortvalue_output(f"present_{kind}_{i}", v)
        self.sess.run_with_iobinding(io)
        return io.copy_outputs_to_cpu()[0], cache


Cache = tuple[list[np.ndarray], list[np.ndarray]]


def new_cache(n_layers: int, batch: int, heads: int, capacity: int, head_dim: int) -> Cache:
    """Zeroed per-layer keys and values [B,h,CAP,d]."""
    shape = (batch, heads, capacity, head_dim)
    return [np.zeros(shape, np.float32) for _ in range(n_layers)], [np.zeros(shape, np.float32) for _ in range(n_layers)]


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
    B, T, M, S = len(scenes), layout.T, layout.M, layout.width
    cap = layout.kv_capacity()
    if backend.capacity != cap:
        raise ValueError(f"the planner's KV capacity is {backend.capacity}, the layout needs {cap}")
    cache = backend.new_cache(B)
    prefixes = [layout.prefix(s.command, codes[b].tolist(), tok.tokenize_history(s.poses.tolist()))
                for b, s in enumerate(scenes)]
    out_bev = np.zeros((B, T, M), np.int64)
    out_act = np.zeros((B, T), np.int64)
    log_bev = np.zeros((B, T, M, voc.n_codes), np.float32)
    log_act = np.zeros((B, T, voc.n_actions), np.float32)
    margin = np.full(B, np.inf)
    rows_b = np.arange(B, dtype=np.int64)
    pad_id = voc.pad_id
    ego = (np.array([ego_state_values(cfg.ego_features, float(s.speeds[-1])) for s in scenes], np.float32)
           if cfg.ego_features else None)

    def call(rows: list[Tokens], w: int, logit_pos: list[int]) -> np.ndarray:
        """One call with every row at write index w; logits [B, len(logit_pos), V]."""
        nonlocal cache
        r0 = rows[0]
        if len(r0) != S:
            raise ValueError(f"a call carries {S} positions per row, not {len(r0)}")
        mask = capacity_mask(r0.types, r0.steps, w, cap, pad=[i == pad_id for i in r0.ids]).numpy()
        width = w + S if getattr(backend, "kv_window", False) else cap  # as the server passes it
        arr = lambda f: np.array([getattr(r, f) for r in rows], np.int64)
        li = (rows_b[:, None] * S + np.asarray(logit_pos, np.int64)[None, :]).reshape(-1)
        logits, cache = backend.run(arr("ids"), arr("steps"), arr("slots"), arr("types"),
                                    np.broadcast_to(mask[:, :width], (B, S, width)).copy(), np.full(B, w, np.int64),
                                    li, cache, ego_state=ego)
        return logits.reshape(B, len(logit_pos), voc.size)

    # Every row has the same layout, so the calls' write indices and masks are shared.
    chunks = [layout.prefill_chunks(p) for p in prefixes]
    for j in range(layout.H):
        call([c[j][1] for c in chunks], chunks[0][j][0], [])
    prev_actions = [p.slice(len(p) - 1, len(p)) for p in prefixes]  # A_0
    for s in range(1, T + 1):
        w = layout.step_write_index(s)
        # (a) [A_{s-1}, Q block] → V_s, in parallel (logits at the M queries).
        logits = call([prev_actions[b] + layout.query_block(s) for b in range(B)], w, list(range(1, M + 1)))
        bl = logits[:, :, voc.bev_start: voc.bev_start + voc.n_codes]
        log_bev[:, s - 1] = bl
        codes_s = bl.argmax(-1) if forced is None else np.stack([f[0][s - 1] for f in forced])
        out_bev[:, s - 1] = codes_s
        for b in range(B):
            margin[b] = min(margin[b], _margin(bl[b]))
        # (b) [V_s, PAD] over the Q block → A_s (logits at the last V).
        logits = call([layout.bev_block(s, codes_s[b].tolist()) + layout.pad(s) for b in range(B)], w + 1, [M - 1])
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


__all__ = ["Scene", "Decoded", "TorchBackend", "OrtBackend", "Cache", "new_cache", "decode", "encode_scene_codes",
           "full_sequence", "TYPE_ACTION", "TYPE_BEV", "TYPE_COMMAND", "TYPE_QUERY"]
