"""Decoder-only planning Transformer with sparse MoE (paper §3.1b), the block attention mask of
docs/DECODING.md (the decode layout) and an explicit KV cache, in the layout the ONNX graph exports."""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from dap_train.config import ModelConfig
from dap_train.model.moe import SparseMoE
from dap_train.model.vocab import NUM_TYPES, TYPE_BEV, TYPE_QUERY, Vocab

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
        z = torch.zeros(c.n_layers, batch, c.n_heads, 0, c.head_dim)
        return z, z.clone()

    def forward(self, input_ids, step_ids, slot_ids, type_ids, attention_mask, past_key, past_value,
                logit_index=None):
        """Returns (logits at logit_index or everywhere, present_key, present_value, aux_loss)."""
        x = self.tok_emb(input_ids) + self.step_emb(step_ids) + self.slot_emb(slot_ids) + self.type_emb(type_ids)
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
        aux = sum(b.moe.aux_loss for b in self.blocks) if self.training else torch.zeros(())
        return logits, torch.stack(keys), torch.stack(values), aux


class PlannerGraph(nn.Module):
    """Export wrapper with the ONNX contract's inputs and outputs."""

    def __init__(self, planner: Planner):
        super().__init__()
        self.planner = planner

    def forward(self, input_ids, step_ids, slot_ids, type_ids, attention_mask, past_key, past_value, logit_index):
        logits, pk, pv, _ = self.planner(input_ids, step_ids, slot_ids, type_ids, attention_mask,
                                         past_key, past_value, logit_index)
        return logits, pk, pv


def count_parameters(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())
