"""Decoder-only planning Transformer with sparse MoE (paper §3.1b), the block attention mask of
docs/DECODING.md (the decode layout), and two cached forms: `Planner.forward` (the cache is a
concatenation of past and new, used by training with an empty cache) and
`Planner.forward_capacity`, the PyTorch reference of the exported graph (a fixed-capacity cache
written at a per-row index, attention over the whole capacity under the caller's mask)."""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from dap_train.config import ModelConfig
from dap_train.model.moe import SparseMoE
from dap_train.model.vocab import NUM_TYPES, TYPE_BEV, TYPE_COMMAND, TYPE_QUERY, Vocab

NEG = -1.0e30


def block_mask(types: list[int], steps: list[int], past_len: int = 0) -> torch.Tensor:
    """Attention mask bool[S, P+S] for the last S of the positions described (True = attend).

    `types`/`steps` describe all P+S positions in sequence order; the first P are the cached
    past, which never holds a query. The rules: a query block sees every earlier real token and
    itself; no real token ever sees a query; a BEV block is bidirectional within its step; the
    rest is causal.
    """
    t = torch.as_tensor(types)
    st = torch.as_tensor(steps)
    n = t.shape[0]
    r = torch.arange(past_len, n).unsqueeze(1)
    c = torch.arange(n).unsqueeze(0)
    qi, qj = (t[r] == TYPE_QUERY), (t[c] == TYPE_QUERY)
    same = st[r] == st[c]
    real = (c <= r) | ((t[r] == TYPE_BEV) & (t[c] == TYPE_BEV) & same)
    return torch.where(qj, qi & same, torch.where(qi, c < r, real))


def capacity_mask(types: list[int], steps: list[int], write_index: int, capacity: int,
                  pad: list[bool] | None = None) -> torch.Tensor:
    """Attention mask bool[S, capacity] of one row of a fixed-capacity call (True = attend).

    The S new positions, described by `types`/`steps`, are written at cache positions
    write_index … write_index+S-1; every cache position before write_index holds a real token of
    the row, every one from write_index+S on is unused. So: the columns before write_index are
    attended, those after the new block are not, and among the new positions the rules of
    `block_mask` hold, except for the positions flagged in `pad`: no other position attends to a
    pad, and a pad attends causally (every earlier column and itself), so that its keys and
    values stay finite."""
    s = len(types)
    if len(steps) != s or (pad is not None and len(pad) != s):
        raise ValueError(f"capacity_mask: {s} types, {len(steps)} steps, {None if pad is None else len(pad)} pad flags")
    if write_index < 0 or write_index + s > capacity:
        raise ValueError(f"capacity_mask: positions {write_index} … {write_index + s - 1} outside the capacity {capacity}")
    t, st = np.asarray(types), np.asarray(steps)
    r, c = np.arange(s)[:, None], np.arange(s)[None, :]
    qi, qj = t[:, None] == TYPE_QUERY, t[None, :] == TYPE_QUERY
    same = st[:, None] == st[None, :]
    real = (c <= r) | ((t[:, None] == TYPE_BEV) & (t[None, :] == TYPE_BEV) & same)
    new = np.where(qj, qi & same, np.where(qi, c < r, real))  # block_mask's rules
    if pad is not None:
        p = np.asarray(pad, dtype=bool)
        new = np.where(p[:, None], c <= r, new & ~p[None, :])
    m = np.zeros((s, capacity), dtype=bool)
    m[:, :write_index] = True
    m[:, write_index:write_index + s] = new
    return torch.from_numpy(m)


class CausalSelfAttention(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.h = cfg.n_heads
        self.d = cfg.head_dim
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model)

    def forward(self, x, mask, past_k, past_v):
        b, s, _ = x.shape
        q, k, v = self.qkv(x).split(self.h * self.d, dim=-1)
        q = q.view(b, s, self.h, self.d).transpose(1, 2)
        k = torch.cat([past_k, k.view(b, s, self.h, self.d).transpose(1, 2)], dim=2)
        v = torch.cat([past_v, v.view(b, s, self.h, self.d).transpose(1, 2)], dim=2)
        if self.training:
            # The fused kernel for training (same function; every row attends to itself at least).
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask.unsqueeze(1))
        else:
            # The explicit form is what the ONNX graph exports and what parity is checked against.
            att = (q @ k.transpose(-1, -2)) * (1.0 / math.sqrt(self.d))
            att = torch.where(mask.unsqueeze(1), att, torch.full_like(att, NEG))
            y = F.softmax(att, dim=-1) @ v
        y = y.transpose(1, 2).reshape(b, s, self.h * self.d)
        return self.proj(y), k, v

    def forward_capacity(self, x, mask, write_index, past_k, past_v):
        """The exported form: the new keys and values written into copies of the fixed-capacity
        caches [B,h,CAP,d] at positions write_index[b] …, attention over the whole capacity
        under `mask` [B,S,CAP] (explicit masked softmax)."""
        b, s, _ = x.shape
        cap = past_k.shape[2]
        q, k, v = self.qkv(x).split(self.h * self.d, dim=-1)
        q = q.view(b, s, self.h, self.d).transpose(1, 2)
        k = k.view(b, s, self.h, self.d).transpose(1, 2)
        v = v.view(b, s, self.h, self.d).transpose(1, 2)
        pos = write_index.view(b, 1) + torch.arange(s)
        if bool((write_index < 0).any()) or bool((pos[:, -1] >= cap).any()):
            raise ValueError(f"write_index {write_index.tolist()} + {s} positions do not fit the capacity {cap}")
        idx = pos.view(b, 1, s, 1).expand(b, self.h, s, self.d)
        pk = past_k.clone().scatter_(2, idx, k)
        pv = past_v.clone().scatter_(2, idx, v)
        att = (q @ pk.transpose(-1, -2)) * (1.0 / math.sqrt(self.d))
        att = torch.where(mask.unsqueeze(1), att, torch.full_like(att, NEG))
        y = F.softmax(att, dim=-1) @ pv
        y = y.transpose(1, 2).reshape(b, s, self.h * self.d)
        return self.proj(y), pk, pv


class Block(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.ln1 = nn.LayerNorm(cfg.d_model)
        self.attn = CausalSelfAttention(cfg)
        self.ln2 = nn.LayerNorm(cfg.d_model)
        self.moe = SparseMoE(cfg.d_model, cfg.d_expert, cfg.n_experts, cfg.expert_top_k)

    def forward(self, x, mask, past_k, past_v):
        a, k, v = self.attn(self.ln1(x), mask, past_k, past_v)
        x = x + a
        x = x + self.moe(self.ln2(x))
        return x, k, v

    def forward_capacity(self, x, mask, write_index, past_k, past_v):
        a, k, v = self.attn.forward_capacity(self.ln1(x), mask, write_index, past_k, past_v)
        x = x + a
        x = x + self.moe(self.ln2(x))
        return x, k, v


class Planner(nn.Module):
    """Token + step + slot-in-step + type embeddings, L blocks, one shared output projection
    over the unified vocabulary (paper Eq. 5)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.vocab = Vocab.from_config(cfg)
        d = cfg.d_model
        self.tok_emb = nn.Embedding(self.vocab.size, d)
        self.step_emb = nn.Embedding(cfg.history_steps + cfg.horizon_steps, d)
        self.slot_emb = nn.Embedding(cfg.bev_tokens, d)
        self.type_emb = nn.Embedding(NUM_TYPES, d)
        # The ego's state (cfg.ego_features) through a two-layer MLP, added at the command position.
        self.ego_mlp = (nn.Sequential(nn.Linear(len(cfg.ego_features), d), nn.GELU(), nn.Linear(d, d))
                        if cfg.ego_features else None)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layers))
        self.ln_f = nn.LayerNorm(d)
        self.head = nn.Linear(d, self.vocab.size, bias=False)
        self.apply(self._init)

    @staticmethod
    def _init(m: nn.Module) -> None:
        if isinstance(m, (nn.Linear, nn.Embedding)):
            nn.init.normal_(m.weight, std=0.02)
            if isinstance(m, nn.Linear) and m.bias is not None:
                nn.init.zeros_(m.bias)

    def empty_cache(self, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
        c = self.cfg
        z = torch.zeros(c.n_layers, batch, c.n_heads, 0, c.head_dim, device=self.head.weight.device)
        return z, z.clone()

    def embed(self, input_ids, step_ids, slot_ids, type_ids, ego_state=None):
        """x = token + step + slot + type embeddings, plus MLP(ego_state) at the command position
        of each row ([B,F] float; required when the configuration has ego features)."""
        x = self.tok_emb(input_ids) + self.step_emb(step_ids) + self.slot_emb(slot_ids) + self.type_emb(type_ids)
        if self.ego_mlp is not None:
            if ego_state is None:
                raise ValueError(f"this planner takes ego_state {list(self.cfg.ego_features)}")
            at_cmd = (type_ids == TYPE_COMMAND).unsqueeze(-1).to(x.dtype)
            x = x + at_cmd * self.ego_mlp(ego_state.to(x.dtype)).unsqueeze(1)
        return x

    def forward(self, input_ids, step_ids, slot_ids, type_ids, attention_mask, past_key, past_value,
                logit_index=None, ego_state=None):
        """Returns (logits at logit_index or everywhere, present_key, present_value, aux_loss)."""
        x = self.embed(input_ids, step_ids, slot_ids, type_ids, ego_state)
        keys, values = [], []
        for i, blk in enumerate(self.blocks):
            x, k, v = blk(x, attention_mask, past_key[i], past_value[i])
            keys.append(k)
            values.append(v)
        x = self.ln_f(x)
        if logit_index is not None:
            # Only the sampled positions need the output projection.
            x = x.gather(1, logit_index.unsqueeze(-1).expand(-1, -1, x.shape[-1]))
        logits = self.head(x)
        aux = sum(b.moe.aux_loss for b in self.blocks) if self.training else logits.new_zeros(())
        return logits, torch.stack(keys), torch.stack(values), aux


    def kv_capacity(self) -> int:
        """CAP: H + T steps of M + 1 positions, and one for the pad of the last call."""
        c = self.cfg
        return (c.history_steps + c.horizon_steps) * (c.bev_tokens + 1) + 1

    def capacity_cache(self, batch: int) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Zeroed per-layer caches [B,h,CAP,d] for `forward_capacity`."""
        c = self.cfg
        shape = (batch, c.n_heads, self.kv_capacity(), c.head_dim)
        return [torch.zeros(shape) for _ in range(c.n_layers)], [torch.zeros(shape) for _ in range(c.n_layers)]

    def forward_capacity(self, input_ids, step_ids, slot_ids, type_ids, attention_mask, write_index,
                         past_keys, past_values, logit_index=None, ego_state=None):
        """The PyTorch reference of the exported graph (docs/ONNX_CONTRACT.md, planner.onnx):
        S new positions per row written at cache positions write_index[b] … of the per-layer
        caches `past_keys`/`past_values` ([B,h,CAP,d] each, not modified), `attention_mask`
        bool[B,S,CAP]. Returns (logits, present_keys, present_values): logits [N,V] at the flat
        indices `logit_index` (b·S + s) into the B·S new positions, or [B,S,V] without it."""
        x = self.embed(input_ids, step_ids, slot_ids, type_ids, ego_state)
        keys, values = [], []
        for i, blk in enumerate(self.blocks):
            x, k, v = blk.forward_capacity(x, attention_mask, write_index, past_keys[i], past_values[i])
            keys.append(k)
            values.append(v)
        x = self.ln_f(x)
        if logit_index is not None:
            x = x.reshape(-1, x.shape[-1])[logit_index]
        return self.head(x), keys, values


def count_parameters(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())
