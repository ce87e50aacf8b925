"""Sequence layout shared by training and decoding (docs/DECODING.md, the decode layout).

Prefix: [C, V_{-H+1}, A_{-H+1}, …, V_0, A_0]. The planner graph writes a fixed-capacity KV
cache of CAP = (H + T)·W + 1 positions (W = M + 1), and every call carries S = W new positions
per row: H prefill chunks of the prefix, then per future step s = 1 … T call (a)
[A_{s-1}, Q_1 … Q_M], whose Q outputs give V_s, and call (b) [V_s, PAD], written over the Q
block, whose last V output gives A_s; the PAD sits where A_s is written by the next call (a).
Positions are factorised into step, slot-in-step and type ids; a Q token takes the step and
slot of the V token it predicts.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from dap_train.config import ModelConfig
from dap_train.model.vocab import TYPE_ACTION, TYPE_BEV, TYPE_COMMAND, TYPE_QUERY, Vocab


@dataclass
class Tokens:
    ids: list[int] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    slots: list[int] = field(default_factory=list)
    types: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.ids)

    def push(self, tok: int, step: int, slot: int, typ: int) -> "Tokens":
        self.ids.append(tok)
        self.steps.append(step)
        self.slots.append(slot)
        self.types.append(typ)
        return self

    def slice(self, start: int, stop: int) -> "Tokens":
        return Tokens(self.ids[start:stop], self.steps[start:stop], self.slots[start:stop], self.types[start:stop])

    def __add__(self, other: "Tokens") -> "Tokens":
        return Tokens(self.ids + other.ids, self.steps + other.steps, self.slots + other.slots,
                      self.types + other.types)


class Layout:
    def __init__(self, cfg: ModelConfig):
        self.cfg = cfg
        self.vocab = Vocab.from_config(cfg)
        self.H, self.T, self.M = cfg.history_steps, cfg.horizon_steps, cfg.bev_tokens

    def future_step(self, s: int) -> int:
        """Step id of future step s (1 … T); history steps are 0 … H-1."""
        return self.H - 1 + s

    def prefix(self, command: int, hist_codes: list[list[int]], hist_actions: list[int]) -> Tokens:
        t = Tokens().push(self.vocab.command(command), 0, 0, TYPE_COMMAND)
        for i in range(self.H):
            t = t + self.bev_block_at(i, hist_codes[i])
            t.push(self.vocab.action(hist_actions[i]), i, 0, TYPE_ACTION)
        return t

    def bev_block_at(self, step_id: int, codes: list[int]) -> Tokens:
        t = Tokens()
        for m, c in enumerate(codes):
            t.push(self.vocab.bev(c), step_id, m, TYPE_BEV)
        return t

    def query_block(self, s: int) -> Tokens:
        t = Tokens()
        for m in range(self.M):
            t.push(self.vocab.query_id, self.future_step(s), m, TYPE_QUERY)
        return t

    def bev_block(self, s: int, codes: list[int]) -> Tokens:
        return self.bev_block_at(self.future_step(s), codes)

    def action(self, s: int, a: int) -> Tokens:
        return Tokens().push(self.vocab.action(a), self.future_step(s), 0, TYPE_ACTION)

    def pad(self, s: int) -> Tokens:
        """The PAD that closes call (b) of step s: where A_s will be written."""
        return Tokens().push(self.vocab.pad_id, self.future_step(s), 0, TYPE_ACTION)

    def prefix_len(self) -> int:
        return 1 + self.H * (self.M + 1)

    # The fixed-capacity call layout (docs/DECODING.md): every call writes W = M + 1 positions.
    @property
    def width(self) -> int:
        return self.M + 1

    def kv_capacity(self) -> int:
        """CAP = (H + T)·W + 1: the last call (b) writes up to position CAP - 1."""
        return (self.H + self.T) * self.width + 1

    def prefill_chunks(self, prefix: Tokens) -> list[tuple[int, Tokens]]:
        """(write index, tokens) of the H prefill calls: prefix[j·W : (j+1)·W] at j·W. The
        prefix's last token, A_0, opens call (a) of step 1."""
        if len(prefix) != self.prefix_len():
            raise ValueError(f"prefix of {len(prefix)} positions, expected {self.prefix_len()}")
        w = self.width
        return [(j * w, prefix.slice(j * w, (j + 1) * w)) for j in range(self.H)]

    def step_write_index(self, s: int) -> int:
        """Write index of call (a) of step s (1 … T); call (b) writes one position later."""
        return self.H * self.width + (s - 1) * self.width
