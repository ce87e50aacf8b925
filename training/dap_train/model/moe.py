"""Sparse mixture-of-experts feed-forward layer: top-k routing with a load-balancing loss."""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


class Expert(nn.Module):
    def __init__(self, d_model: int, d_hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(d_model, d_hidden)
        self.fc2 = nn.Linear(d_hidden, d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class SparseMoE(nn.Module):
    """Each token goes to its top-k experts, weighted by the renormalised router softmax.

    In evaluation the experts are evaluated densely and combined with zero weight for the
    unselected ones: the same function as token dispatch (`_dispatch`, used in training). The
    exported planner graph dispatches (each expert runs on its routed tokens only, in index
    order, dap_train.export.planner_graph); the FLOPs in the manifest count only the k selected
    experts, which is what the model needs.
    """

    def __init__(self, d_model: int, d_hidden: int, n_experts: int, top_k: int):
        super().__init__()
        self.n_experts = n_experts
        self.top_k = top_k
        self.router = nn.Linear(d_model, n_experts, bias=False)
        self.experts = nn.ModuleList(Expert(d_model, d_hidden) for _ in range(n_experts))
        self.aux_loss = torch.zeros(())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        probs = F.softmax(self.router(x), dim=-1)  # [B,S,E]
        top_w, top_i = probs.topk(self.top_k, dim=-1)
        top_w = top_w / top_w.sum(-1, keepdim=True)
        gates = torch.zeros_like(probs).scatter(-1, top_i, top_w)  # [B,S,E]
        if self.training:
            # Switch-style balance loss: E · Σ_e (fraction routed to e) · (mean router prob of e).
            routed = (gates > 0).float().mean(dim=(0, 1)) / self.top_k
            self.aux_loss = self.n_experts * (routed * probs.mean(dim=(0, 1))).sum()
            return self._dispatch(x, gates)
        out = torch.stack([e(x) for e in self.experts], dim=-1)  # [B,S,D,E]
        return (out * gates.unsqueeze(-2)).sum(-1)

    def _dispatch(self, x: torch.Tensor, gates: torch.Tensor) -> torch.Tensor:
        """Token dispatch for training: each expert runs on its routed tokens only (k/E of the
        dense FLOPs); the same function as the dense form above."""
        flat = x.reshape(-1, x.shape[-1])
        g = gates.reshape(-1, self.n_experts)
        out = torch.zeros_like(flat)
        for e, expert in enumerate(self.experts):
            rows = g[:, e].nonzero().squeeze(-1)  # may be empty: then the expert adds nothing
            out.index_add_(0, rows, (expert(flat[rows]) * g[rows, e].unsqueeze(-1)).to(out.dtype))
        return out.view_as(x)
