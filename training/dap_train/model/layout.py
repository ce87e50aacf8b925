"""Sequence layout shared by training and decoding (docs/DECODING.md, the decode layout).

Prefix: [C, V_{-H+1}, A_{-H+1}, …, V_0, A_0]. Each future step s = 1 … T is decoded in two
planner calls: (a) [A_{s-1}, Q_1 … Q_M] (the first call also carries the prefix), whose Q
outputs give V_s; the Q positions are then dropped from the cache; (b) [V_s], whose last
output gives A_s. Positions are factorised into step, slot-in-step and type ids; a Q token
takes the step and slot of the V token it predicts.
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

    def prefix_len(self) -> int:
        return 1 + self.H * (self.M + 1)
