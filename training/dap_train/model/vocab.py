"""The unified vocabulary (paper §3.1b): disjoint ranges for command, BEV code and action
tokens, then the special tokens. The manifest carries these ranges to the server."""
from __future__ import annotations

from dataclasses import dataclass

from dap_train.config import ModelConfig

# Token types, the type-embedding index of each position.
TYPE_COMMAND, TYPE_BEV, TYPE_ACTION, TYPE_QUERY = 0, 1, 2, 3
NUM_TYPES = 4


@dataclass(frozen=True)
class Vocab:
    n_commands: int
    n_codes: int
    n_actions: int

    @classmethod
    def from_config(cls, cfg: ModelConfig) -> "Vocab":
        return cls(cfg.n_commands, cfg.codebook_size, cfg.actions.num_actions)

    @property
    def command_start(self) -> int:
        return 0

    @property
    def bev_start(self) -> int:
        return self.n_commands

    @property
    def action_start(self) -> int:
        return self.bev_start + self.n_codes

    @property
    def query_id(self) -> int:
        return self.action_start + self.n_actions

    @property
    def pad_id(self) -> int:
        return self.query_id + 1

    @property
    def size(self) -> int:
        return self.pad_id + 1

    def command(self, c: int) -> int:
        return self.command_start + c

    def bev(self, code: int) -> int:
        return self.bev_start + code

    def action(self, a: int) -> int:
        return self.action_start + a

    def to_manifest(self) -> dict:
        return {
            "size": self.size,
            "command": [self.command_start, self.n_commands],
            "bev": [self.bev_start, self.n_codes],
            "action": [self.action_start, self.n_actions],
            "query": self.query_id,
            "pad": self.pad_id,
        }
