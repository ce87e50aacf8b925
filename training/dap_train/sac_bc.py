"""Stage II: offline SAC-BC fine-tuning over the κ–a action tokens (paper §3.2).

The only action is the trajectory token A_t; the state is the causal prefix ctx_t = [C, V…, A_{t−1},
V_t], whose last position (the last BEV token of step t, `SequenceBatch.a_pred_pos`) is where the
planner emits A_t. On the logged (teacher-forced) sequence, at every future step t = 1 … T:

  policy      π_φ(·|ctx_t) = softmax of the planner's logits over the action range (Eq. 5b);
  critics     Q_θi(ctx_t, ·) ∈ R^A, i = 1, 2: `CriticHeads`, MLPs on the planner's final hidden
              state at that position (detached: the critic loss trains the heads only), with
              target copies Q̄_θ̄i updated by Polyak averaging θ̄ ← (1−τ)θ̄ + τθ;
  soft value  V̄(ctx) = Σ_a π(a|ctx)[min_i Q̄_i(ctx,a) − α log π(a|ctx)]   (the expectation in y_t,
              summed exactly over the discrete actions);
  target      y_t = Σ_{k=0}^{n−1} γ^k r_{t+k} + γ^n V̄(ctx_{t+n})  with n = n_step = 3 (§4): the
              paper's one-step y_t = r_t + γ V̄(ctx_{t+1}) taken over n logged steps. The logged
              horizon ends after step T, so returns are truncated there and a target whose
              bootstrap state would lie beyond T has no bootstrap term;
  critic      L_critic = ½ Σ_i (Q_i(ctx_t,A_t) − y_t)² + α_cql Σ_i [log Σ_a e^{Q_i(ctx_t,a)} − Q_i(ctx_t,A_t)];
  actor       L_actor = α Σ_a π log π − Σ_a π min_i Q_i(ctx,a)   (exact summation, Q detached);
  SAC         L_SAC = λ_critic L_critic + λ_actor L_actor;
  BC          Adv_t = min_i Q_i(ctx_t,A_t^gt) − Σ_a π(a|ctx_t) min_i Q_i(ctx_t,a),
              w_t = clip(exp(Adv_t/λ_awac), ≤ w_max) (no gradient), L_BC = E[w_t · (−log π(A_t^gt|ctx_t))];
  total       L = L_SAC + λ L_BC (+ λ_bev · the BEV cross-entropy, which keeps the BEV tokens
              supervised as in Stage I, and the MoE balance loss; 0 turns either off).

With `sampled_bev` > 0 the BEV input tokens of each sequence are replaced, with that probability,
by the planner's own greedy predictions (a gradient-free pass, Stage I's scheduled sampling at the
BEV tokens only), so that the states ctx_t are the ones the planner decodes from; the BEV
cross-entropy keeps the logged tokens as its targets, and the actions stay logged.

For the first `critic_warmup` fraction of the steps the actor term is off (the critics and the
AWAC-weighted BC term train alone), so that the policy does not chase the argmax of untrained
Q heads. Every expectation is a mean over the batch and the T steps. Optimiser: AdamW (lr 1e-4, weight
decay 1e-4) over the planner and both critics, gradients clipped at norm 1.0 (§4).
"""
from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from .planner import Planner
from .train import SequenceBatch, sampled_inputs


@dataclass
class SACBCConfig:
    gamma: float = 0.95  # γ
    n_step: int = 3  # n_step of §4
    alpha: float = 0.05  # α, the fixed entropy weight
    alpha_cql: float = 0.1  # α_cql
    lambda_critic: float = 1.0
    lambda_actor: float = 1.0
    lambda_bc: float = 1.0  # λ of the total objective
    lambda_awac: float = 1.0  # λ_awac, the AWAC temperature
    awac_max_weight: float = 20.0  # the clip on w_t
    lambda_bev: float = 0.25
    lambda_balance: float = 0.01  # the MoE load-balancing loss, as in Stage I
    tau: float = 0.005  # Polyak rate of the target critics
    lr: float = 1e-4
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    # The first fraction of the steps trains the critics (and the BC term) with the actor term off,
    # so that the policy is not pushed towards the argmax of freshly initialised Q heads.
    critic_warmup: float = 0.5
    # Scheduled sampling as Stage I ends it: each logged BEV input token is replaced by the
    # planner's own greedy prediction with this probability, so that the states Stage II trains on
    # are the ones it decodes from; the action inputs stay logged, so every transition is the
    # logged one. 0 keeps the sequences teacher-forced.
    sampled_bev: float = 0.0


class QHead(nn.Module):
    def __init__(self, d_model: int, n_actions: int, hidden: int | None = None):
        super().__init__()
        h = hidden or d_model
        self.net = nn.Sequential(nn.LayerNorm(d_model), nn.Linear(d_model, h), nn.GELU(), nn.Linear(h, n_actions))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class CriticHeads(nn.Module):
    """Twin Q heads over the action vocabulary and their target copies (not trained by the optimiser)."""

    def __init__(self, d_model: int, n_actions: int, hidden: int | None = None):
        super().__init__()
        self.q = nn.ModuleList(QHead(d_model, n_actions, hidden) for _ in range(2))
        self.target = copy.deepcopy(self.q)
        for p in self.target.parameters():
            p.requires_grad_(False)

    @classmethod
    def for_planner(cls, planner: Planner) -> "CriticHeads":
        return cls(planner.cfg.d_model, planner.vocab.n_actions)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        """[..., d] → [2, ..., A]."""
        return torch.stack([q(h) for q in self.q])

    @torch.no_grad()
    def target_q(self, h: torch.Tensor) -> torch.Tensor:
        return torch.stack([q(h) for q in self.target])

    def trainable_parameters(self):
        return self.q.parameters()

    @torch.no_grad()
    def polyak_update(self, tau: float) -> None:
        polyak_update(self.target, self.q, tau)


# ------------------------------------------------------------------------------ the terms


@torch.no_grad()
def polyak_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """θ̄ ← (1 − τ) θ̄ + τ θ, parameter by parameter."""
    for t, s in zip(target.parameters(), source.parameters()):
        t.mul_(1.0 - tau).add_(s, alpha=tau)


def gather_actions(q: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Q(s, a) for q [..., A] and actions [...]."""
    return q.gather(-1, actions.unsqueeze(-1)).squeeze(-1)


def cql_penalty(q: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """log Σ_a e^{Q(s,a)} − Q(s, a_data), elementwise [...] for q [..., A]."""
    return torch.logsumexp(q, -1) - gather_actions(q, actions)


def soft_value(q_min: torch.Tensor, logits: torch.Tensor, alpha: float) -> torch.Tensor:
    """Σ_a π(a)[Q(a) − α log π(a)] with π = softmax(logits), exactly; [...] for [..., A]."""
    logp = F.log_softmax(logits, -1)
    return (logp.exp() * (q_min - alpha * logp)).sum(-1)


def actor_loss(logits: torch.Tensor, q_min: torch.Tensor, alpha: float) -> torch.Tensor:
    """Σ_a π(a)[α log π(a) − Q(a)], elementwise [...]; q_min carries no gradient."""
    return -soft_value(q_min.detach(), logits, alpha)


def advantage(q_min: torch.Tensor, logits: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """Adv = min_i Q(s, a_gt) − Σ_a π(a|s) min_i Q(s, a)."""
    pi = F.softmax(logits, -1)
    return gather_actions(q_min, actions) - (pi * q_min).sum(-1)


def awac_weights(q_min: torch.Tensor, logits: torch.Tensor, actions: torch.Tensor, temperature: float,
                 max_weight: float) -> torch.Tensor:
    """w = exp(Adv / λ_awac) clipped at max_weight, without gradient."""
    with torch.no_grad():
        return torch.exp(advantage(q_min, logits, actions) / temperature).clamp(max=max_weight)


def n_step_targets(rewards: torch.Tensor, next_values: torch.Tensor, gamma: float, n: int) -> torch.Tensor:
    """y_t [B,T] = Σ_{k<n, t+k≤T} γ^k r_{t+k} + γ^n V(ctx_{t+n}) where t+n ≤ T, else no bootstrap.

    rewards[:, t−1] = r_t; next_values[:, t−1] = V̄(ctx_t), the soft value of the state at step t."""
    B, T = rewards.shape
    y = torch.zeros_like(rewards)
    for t in range(T):
        for k in range(n):
            if t + k < T:
                y[:, t] += gamma ** k * rewards[:, t + k]
        if t + n < T:
            y[:, t] += gamma ** n * next_values[:, t + n]
    return y


# ------------------------------------------------------------------------------ the trainer


class SACBCTrainer:
    """Offline SAC-BC updates of a Stage-I planner on `SequenceBatch` rows that carry rewards."""

    def __init__(self, planner: Planner, critic_heads: CriticHeads | None = None, cfg: SACBCConfig = SACBCConfig()):
        self.planner = planner
        self.critics = critic_heads or CriticHeads.for_planner(planner)
        self.cfg = cfg
        params = list(planner.parameters()) + list(self.critics.trainable_parameters())
        self.opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        self._params = params

    def forward(self, sb: SequenceBatch, idx: torch.Tensor, g: torch.Generator | None = None):
        """One pass over rows `idx`: (policy logits [B,T,A], hidden [B,T,d], BEV CE, balance loss) at
        the action positions; teacher-forced, or with the BEV inputs sampled (`sampled_bev`, drawn
        from `g`)."""
        tgt = sb.ids[idx]
        ids = sampled_inputs(self.planner, sb, idx, self.cfg.sampled_bev, 0.0, g)
        b = ids.shape[0]
        mask = sb.mask.unsqueeze(0).expand(b, -1, -1)
        kept = []
        # The final hidden states (the planner returns logits only), caught at its last LayerNorm.
        hook = self.planner.ln_f.register_forward_hook(lambda _m, _i, out: kept.append(out))
        try:
            # The output projection only where a loss is taken: the action slots, then the queries.
            na = sb.a_pred_pos.numel()
            at = torch.cat([sb.a_pred_pos, sb.q_pos]).unsqueeze(0).expand(b, -1)
            logits, _, _, aux = self.planner(ids, sb.steps[idx], sb.slots[idx], sb.types[idx], mask,
                                             *self.planner.empty_cache(b), at)
        finally:
            hook.remove()
        voc = sb.vocab
        act_logits = logits[:, :na, voc.action_start:voc.action_start + voc.n_actions]
        bev_logits = logits[:, na:, voc.bev_start:voc.bev_start + voc.n_codes]
        l_bev = F.cross_entropy(bev_logits.reshape(-1, voc.n_codes), (tgt[:, sb.v_target_pos] - voc.bev_start).reshape(-1))
        return act_logits, kept[0][:, sb.a_pred_pos], l_bev, aux

    def losses(self, sb: SequenceBatch, idx: torch.Tensor, actor: bool = True,
               g: torch.Generator | None = None) -> tuple[torch.Tensor, dict]:
        c = self.cfg
        if sb.rewards is None:
            raise ValueError("SAC-BC needs a SequenceBatch with per-step rewards")
        actions = sb.actions[idx]  # [B,T]
        rewards = sb.rewards[idx]
        logits, hidden, l_bev, aux = self.forward(sb, idx, g)
        h = hidden.detach()
        q = self.critics(h)  # [2,B,T,A]
        with torch.no_grad():
            q_targ = self.critics.target_q(h).min(0).values
            v_next = soft_value(q_targ, logits.detach(), c.alpha)  # V̄(ctx_t) [B,T]
            y = n_step_targets(rewards, v_next, c.gamma, c.n_step)
        q_data = gather_actions(q, actions.unsqueeze(0).expand(2, -1, -1))  # [2,B,T]
        td = 0.5 * ((q_data - y.unsqueeze(0)) ** 2).sum(0)
        cql = cql_penalty(q, actions.unsqueeze(0).expand(2, -1, -1)).sum(0)
        l_critic = (td + c.alpha_cql * cql).mean()
        q_min = q.min(0).values.detach()
        l_actor = actor_loss(logits, q_min, c.alpha).mean()
        w = awac_weights(q_min, logits.detach(), actions, c.lambda_awac, c.awac_max_weight)
        nll = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), actions.reshape(-1), reduction="none").view_as(w)
        l_bc = (w * nll).mean()
        l_sac = c.lambda_critic * l_critic + (c.lambda_actor * l_actor if actor else 0.0 * l_actor)
        total = l_sac + c.lambda_bc * l_bc + c.lambda_bev * l_bev + c.lambda_balance * aux
        parts = {"total": total.item(), "sac": l_sac.item(), "critic": l_critic.item(), "td": td.mean().item(),
                 "cql": cql.mean().item(), "actor": l_actor.item(), "bc": l_bc.item(), "bev": l_bev.item(),
                 "awac_w": w.mean().item(), "q_data": q_data.mean().item(), "target": y.mean().item()}
        return total, parts

    def step(self, sb: SequenceBatch, idx: torch.Tensor, actor: bool = True, g: torch.Generator | None = None) -> dict:
        """One update; with `actor` False the actor term is left out (the critic warm-up)."""
        self.planner.train()
        loss, parts = self.losses(sb, idx, actor, g)
        self.opt.zero_grad()
        loss.backward()
        parts["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(self._params, self.cfg.grad_clip))
        self.opt.step()
        self.critics.polyak_update(self.cfg.tau)
        return parts


def train_sac_bc(planner: Planner, sb: SequenceBatch, steps: int, batch: int = 16, cfg: SACBCConfig = SACBCConfig(),
                 critics: CriticHeads | None = None, seed: int = 0, log=print) -> tuple[CriticHeads, dict]:
    g = torch.Generator().manual_seed(seed)
    tr = SACBCTrainer(planner, critics, cfg)
    parts: dict = {}
    for it in range(steps):
        idx = torch.randint(0, len(sb), (min(batch, len(sb)),), generator=g)
        parts = tr.step(sb, idx, actor=it >= cfg.critic_warmup * steps, g=g)
        if it % max(1, steps // 5) == 0 or it == steps - 1:
            log(f"sac-bc {it}/{steps} " + " ".join(f"{k} {v:.4f}" for k, v in parts.items()))
    planner.eval()
    return tr.critics, parts
