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
Q heads. Before any joint step, `critic_pretrain_steps` > 0 fits the critics alone (policy
evaluation of the Stage-I planner under the same TD + CQL loss) on the planner's hidden states and
logits, computed once for `critic_pretrain_rows` sequences: a few hundred joint steps are far too
few for Q heads that start from random weights, and a critic that has not learnt to tell the
actions apart in a state ranks them by how often they occur in the data, which makes the actor
collapse onto the most frequent action (going straight) everywhere.

With `entropy_target` > 0, α is not fixed but tuned as in SAC's automatic temperature (Haarnoja
et al. 2018b): log α follows the gradient of α·(H(π) − H̄), so that the policy's mean entropy H(π)
tracks H̄ = entropy_target × the mean entropy of the Stage-I policy on the training sequences. The
actor then keeps the spread of the behaviour policy (1.0 keeps it all) and moves its mass where the
critics rank the actions higher, instead of sharpening onto the argmax of Q. α never exceeds
`alpha_max`: a target that the BC term keeps out of reach would otherwise raise it without bound.

Every expectation is a mean over the batch and the T steps. Optimiser: AdamW (lr 1e-4, weight
decay 1e-4) over the planner and both critics, gradients clipped at norm 1.0 (§4).
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from dap_train.model.planner import Planner
from dap_train.train.bc import SequenceBatch, sampled_inputs


@dataclass
class SACBCConfig:
    gamma: float = 0.95  # γ
    n_step: int = 3  # n_step of §4
    alpha: float = 0.05  # α, the fixed entropy weight
    alpha_cql: float = 0.1  # α_cql
    lambda_critic: float = 1.0
    lambda_actor: float = 1.0
    lambda_bc: float = 1.0  # λ of the total objective
    # λ_awac, the AWAC temperature. At 1 the weights exp(A/λ_awac) of the fitted critics average
    # 6.7 against a clip of 20, so the BC term follows the critics' overfitted advantages rather
    # than the logged actions. Measured on dap-small (λ = 10, 2,000 val scenes, `expected` rule,
    # against BC's 5.38 m / 6.60%): 1 gave 5.92 m / 6.05% collisions, 10 gave 5.58 m / 5.25%.
    lambda_awac: float = 10.0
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
    # logged one. 0 keeps the sequences teacher-forced. Measured on dap-small (λ = 10, fitted
    # critics, 5,000 test scenes): 1.0 halves Stage II's L2 loss against BC (+0.61 m against
    # +1.05 m at 4 s) and its collision gap (+0.18 points against +0.38).
    sampled_bev: float = 1.0
    # Critic pre-training (see the module docstring): this many critic-only updates, on the
    # features of this many sequences, in batches of this many, at this learning rate. 0 skips it.
    critic_pretrain_steps: int = 3000
    critic_pretrain_rows: int = 4096
    critic_pretrain_batch: int = 256
    critic_pretrain_lr: float = 1e-3
    # Automatic temperature: > 0 tunes α so that the policy's entropy tracks this fraction of the
    # Stage-I policy's; α starts at `alpha` and log α moves at `alpha_lr`. 0 keeps α fixed.
    entropy_target: float = 0.0
    alpha_lr: float = 0.03
    # The automatic α's ceiling. Without one, a target the BC term keeps out of reach drives α up
    # without bound and the soft Bellman target r + γ(V + αH) with it (measured on dap-small,
    # λ = 10, H̄ = the Stage-I entropy: α 0.05 → 89 in 300 steps, TD error 2 → 33,000).
    alpha_max: float = 1.0
    # Counterfactual critic targets (dap_train.train.counterfactual): K candidate actions per state whose
    # critic values are regressed towards y_t + Δ(ctx_t, a), weighted by lambda_cf. 0 leaves the
    # critics with the logged transitions only, as in the paper.
    counterfactual_actions: int = 0
    lambda_cf: float = 1.0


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


def entropy(logits: torch.Tensor) -> torch.Tensor:
    """H(softmax(logits)) in nats, elementwise [...] for [..., A]."""
    logp = F.log_softmax(logits, -1)
    return -(logp.exp() * logp).sum(-1)


def critic_loss(critics: "CriticHeads", h: torch.Tensor, logits: torch.Tensor, actions: torch.Tensor,
                rewards: torch.Tensor, cfg: SACBCConfig, alpha: float,
                counterfactual: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, dict]:
    """L_critic on hidden states h [B,T,d] (no gradient reaches them) with the policy `logits`
    [B,T,A] in the soft value of the targets; returns the loss and its parts ([B,T] or [2,B,T]).
    With `counterfactual` = (candidate actions [B,T,K], Δ [B,T,K]), λ_cf · ½ Σ_i mean_k
    (Q_i(ctx_t, a_k) − (y_t + Δ_k))² is added (dap_train.train.counterfactual)."""
    q = critics(h.detach())  # [2,B,T,A]
    with torch.no_grad():
        q_targ = critics.target_q(h).min(0).values
        v_next = soft_value(q_targ, logits.detach(), alpha)  # V̄(ctx_t) [B,T]
        y = n_step_targets(rewards, v_next, cfg.gamma, cfg.n_step)
    a2 = actions.unsqueeze(0).expand(2, -1, -1)
    q_data = gather_actions(q, a2)  # [2,B,T]
    td = 0.5 * ((q_data - y.unsqueeze(0)) ** 2).sum(0)
    cql = cql_penalty(q, a2).sum(0)
    loss = td + cfg.alpha_cql * cql
    parts = {"q": q, "q_data": q_data, "y": y, "td": td, "cql": cql}
    if counterfactual is not None:
        cand, delta = counterfactual
        q_cf = q.gather(-1, cand.unsqueeze(0).expand(2, -1, -1, -1))  # [2,B,T,K]
        parts["cf"] = 0.5 * ((q_cf - (y.unsqueeze(-1) + delta).unsqueeze(0)) ** 2).sum(0).mean(-1)
        loss = loss + cfg.lambda_cf * parts["cf"]
    return loss.mean(), parts


def counterfactual_rows(sb: SequenceBatch, idx: torch.Tensor, cfg: SACBCConfig):
    """(candidate actions, Δ) of rows `idx` when the config uses them, else None; an error when it
    asks for them and the batch was built without."""
    if cfg.counterfactual_actions <= 0:
        return None
    if sb.cf_actions is None or sb.cf_delta is None:
        raise ValueError(f"counterfactual_actions={cfg.counterfactual_actions} needs a SequenceBatch built with "
                         "counterfactual targets (SequenceBatch.from_samples(..., counterfactual=...))")
    return sb.cf_actions[idx], sb.cf_delta[idx]


@torch.no_grad()
def critic_diagnostics(q: torch.Tensor, logits: torch.Tensor, actions: torch.Tensor,
                       counterfactual: tuple[torch.Tensor, torch.Tensor] | None = None, bad: float = -0.5) -> dict:
    """How the critics q [2,B,T,A] rank the logged actions: the share of states whose argmax of
    min_i Q is the logged action, the mean rank of the logged action (0 = best), and the same
    share for the policy's argmax, for comparison. With counterfactual (candidates [B,T,K],
    Δ [B,T,K]): the share of the candidates whose detour costs more than −`bad` reward that the
    critics value below the logged action, and the same share under the policy's logits."""
    q_min = q.min(0).values
    qa = gather_actions(q_min, actions)
    out = {"q_argmax_is_logged": float((q_min.argmax(-1) == actions).float().mean()),
           "logged_rank": float((q_min > qa.unsqueeze(-1)).sum(-1).float().mean()),
           "pi_argmax_is_logged": float((logits.argmax(-1) == actions).float().mean())}
    if counterfactual is not None:
        cand, delta = counterfactual
        worse = delta < bad
        if worse.any():
            below_q = q_min.gather(-1, cand) < qa.unsqueeze(-1)
            below_pi = logits.gather(-1, cand) < gather_actions(logits, actions).unsqueeze(-1)
            out["q_bad_detour_below_logged"] = float(below_q[worse].float().mean())
            out["pi_bad_detour_below_logged"] = float(below_pi[worse].float().mean())
    return out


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
        self.log_alpha = torch.tensor(float(cfg.alpha)).log().requires_grad_(cfg.entropy_target > 0)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr) if cfg.entropy_target > 0 else None
        if self.alpha_opt is not None and not cfg.alpha_max > 0:
            raise ValueError(f"alpha_max={cfg.alpha_max}: the automatic temperature needs a ceiling > 0")
        self.log_alpha_max = math.log(cfg.alpha_max) if self.alpha_opt is not None else math.inf
        self.target_entropy: float | None = None  # H̄, set by set_target_entropy

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    def set_target_entropy(self, stage1_entropy: float) -> float:
        """H̄ = entropy_target × the Stage-I policy's mean entropy (nats)."""
        self.target_entropy = self.cfg.entropy_target * stage1_entropy
        return self.target_entropy

    @torch.no_grad()
    def features(self, sb: SequenceBatch, idx: torch.Tensor, g: torch.Generator | None = None,
                 chunk: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
        """The policy logits [N,T,A] and hidden states [N,T,d] of rows `idx`, a chunk at a time.
        The planner stays in training mode: the same function as eval mode (planner.py, moe.py),
        with the fused attention and the routed experts, about twice as fast on a CPU."""
        self.planner.train()
        out = []
        for i in range(0, len(idx), chunk):
            logits, hidden = self.forward(sb, idx[i:i + chunk], g)[:2]
            out.append((logits.clone(), hidden))  # a copy: the slice would keep the whole output alive
        return torch.cat([o[0] for o in out]), torch.cat([o[1] for o in out])

    def pretrain_critics(self, sb: SequenceBatch, g: torch.Generator, log=print) -> dict:
        """`critic_pretrain_steps` critic-only updates (own AdamW, Polyak targets) on cached
        features of `critic_pretrain_rows` random rows; the planner is not changed. The last
        eighth of the rows is held out for the diagnostics. Sets H̄ when α is tuned."""
        c = self.cfg
        rows = torch.randperm(len(sb), generator=g)[:min(c.critic_pretrain_rows, len(sb))]
        logits, hidden = self.features(sb, rows, g)
        stage1_entropy = float(entropy(logits).mean())
        if self.alpha_opt is not None:
            self.set_target_entropy(stage1_entropy)
        actions, rewards = sb.actions[rows], sb.rewards[rows]
        cf = counterfactual_rows(sb, rows, c)
        n_fit = max(1, len(rows) - len(rows) // 8)
        opt = torch.optim.AdamW(self.critics.trainable_parameters(), lr=c.critic_pretrain_lr,
                                weight_decay=c.weight_decay)
        parts: dict = {}
        for it in range(c.critic_pretrain_steps):
            b = torch.randint(0, n_fit, (min(c.critic_pretrain_batch, n_fit),), generator=g)
            loss, p = critic_loss(self.critics, hidden[b], logits[b], actions[b], rewards[b], c, self.alpha,
                                  None if cf is None else (cf[0][b], cf[1][b]))
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(list(self.critics.trainable_parameters()), c.grad_clip)
            opt.step()
            self.critics.polyak_update(c.tau)
            if it % max(1, c.critic_pretrain_steps // 5) == 0 or it == c.critic_pretrain_steps - 1:
                parts = {"critic": loss.item(), "td": p["td"].mean().item(), "cql": p["cql"].mean().item(),
                         **({"cf": p["cf"].mean().item()} if "cf" in p else {})}
                log(f"critic pre-training {it}/{c.critic_pretrain_steps} "
                    + " ".join(f"{k} {v:.4f}" for k, v in parts.items()))
        held = slice(n_fit, len(rows)) if len(rows) > n_fit else slice(0, len(rows))
        with torch.no_grad():
            _, p = critic_loss(self.critics, hidden[held], logits[held], actions[held], rewards[held], c, self.alpha,
                               None if cf is None else (cf[0][held], cf[1][held]))
        cf_held = None if sb.cf_actions is None else (sb.cf_actions[rows][held], sb.cf_delta[rows][held])
        parts.update({"held_td": p["td"].mean().item(), "held_cql": p["cql"].mean().item(),
                      **({"held_cf": p["cf"].mean().item()} if "cf" in p else {}),
                      **critic_diagnostics(p["q"], logits[held], actions[held], cf_held),
                      "stage1_entropy": stage1_entropy})
        log("critic pre-training, held-out rows: " + " ".join(f"{k} {v:.4f}" for k, v in parts.items()))
        return parts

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
                                             *self.planner.empty_cache(b), at, ego_state=sb.ego_at(idx))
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
        h_pi = float(entropy(logits.detach()).mean())
        if self.alpha_opt is not None and self.target_entropy is None:
            self.set_target_entropy(h_pi)  # no pre-training: H̄ from the first batch
        alpha = self.alpha
        l_critic, p = critic_loss(self.critics, hidden, logits, actions, rewards, c, alpha,
                                  counterfactual_rows(sb, idx, c))
        td, cql, q_data, y = p["td"], p["cql"], p["q_data"], p["y"]
        q_min = p["q"].min(0).values.detach()
        l_actor = actor_loss(logits, q_min, alpha).mean()
        w = awac_weights(q_min, logits.detach(), actions, c.lambda_awac, c.awac_max_weight)
        nll = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), actions.reshape(-1), reduction="none").view_as(w)
        l_bc = (w * nll).mean()
        l_sac = c.lambda_critic * l_critic + (c.lambda_actor * l_actor if actor else 0.0 * l_actor)
        total = l_sac + c.lambda_bc * l_bc + c.lambda_bev * l_bev + c.lambda_balance * aux
        parts = {"total": total.item(), "sac": l_sac.item(), "critic": l_critic.item(), "td": td.mean().item(),
                 "cql": cql.mean().item(), "actor": l_actor.item(), "bc": l_bc.item(), "bev": l_bev.item(),
                 "awac_w": w.mean().item(), "q_data": q_data.mean().item(), "target": y.mean().item(),
                 "entropy": h_pi, "alpha": alpha, **({"cf": p["cf"].mean().item()} if "cf" in p else {})}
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
        if actor and self.alpha_opt is not None:
            # SAC's temperature loss α·(H − H̄): α falls while the policy is more spread out than H̄.
            l_alpha = self.log_alpha.exp() * (parts["entropy"] - self.target_entropy)
            self.alpha_opt.zero_grad()
            l_alpha.backward()
            self.alpha_opt.step()
            with torch.no_grad():
                self.log_alpha.clamp_(max=self.log_alpha_max)
        return parts


def train_sac_bc(planner: Planner, sb: SequenceBatch, steps: int, batch: int = 16, cfg: SACBCConfig = SACBCConfig(),
                 critics: CriticHeads | None = None, seed: int = 0, log=print) -> tuple[CriticHeads, dict]:
    g = torch.Generator().manual_seed(seed)
    tr = SACBCTrainer(planner, critics, cfg)
    parts: dict = {}
    pre = tr.pretrain_critics(sb, g, log) if cfg.critic_pretrain_steps > 0 else {}
    for it in range(steps):
        idx = torch.randint(0, len(sb), (min(batch, len(sb)),), generator=g)
        parts = tr.step(sb, idx, actor=it >= cfg.critic_warmup * steps, g=g)
        if it % max(1, steps // 5) == 0 or it == steps - 1:
            log(f"sac-bc {it}/{steps} " + " ".join(f"{k} {v:.4f}" for k, v in parts.items()))
    planner.eval()
    return tr.critics, {**parts, **{f"pretrain_{k}": v for k, v in pre.items()}}
