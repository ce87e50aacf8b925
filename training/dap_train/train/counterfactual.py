"""Counterfactual returns of actions the expert did not take (Stage II's critic targets for them).

The logged data hold one action per state, the expert's, and the expert hardly ever collides.
A critic fitted on those transitions alone never sees what a swerve into the next car or a hard
acceleration towards the lead vehicle costs: the CQL term only pushes every unlogged action down
alike. Yet each step's reward is a function of the ego's pose and of the logged scene (lane
centre lines, the other agents' boxes at that step, dap_train.train.rewards), so it can be computed
for any action, not only the logged one.

For a state ctx_t (before step t of the logged future, t = 1 … T) and a candidate action a:
  - the ego starts where the logged action tokens A_1 … A_{t−1} (the closed-loop fit of the
    logged future that the planner is trained on) leave it, takes a for step t, then the logged
    tokens A_{t+1}, … again, each integrated as `ActionTokenizer.detokenize` does;
  - over the n-step window of the TD target (steps t … t+n−1, within the horizon) its rewards
    are r′_{t+k}, and those of the logged tokens themselves are r_{t+k};
  - Δ(ctx_t, a) = Σ_{k<n, t+k≤T} γ^k (r′_{t+k} − r_{t+k}),
so that Δ = 0 for the logged action. Stage II regresses the critics at K candidate actions per state
(half near the logged action, half from the whole vocabulary, `candidate_actions`) towards y_t + Δ(ctx_t, a), where y_t is the logged n-step target (dap_train.train.sac_bc):
the same bootstrap as the logged action, the reward difference of the detour on top. The agents
do not react to the detour (they are logged), which is the open-loop metrics' view as well.

This extends the paper's §3.2, whose critic targets use the logged transitions only.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from dap_train.model.action_tokens import ActionTokenizer
from dap_train.train.rewards import (RewardConfig, clearance_at, combine, distance_to_polylines, history_rates,
                                     kinematics, reference_speed, wrap)


@dataclass(frozen=True)
class CounterfactualSpec:
    actions: int  # K candidate actions per state (`candidate_actions`)
    gamma: float
    n_step: int
    seed: int = 0


def integrate(state: tuple, kappa: np.ndarray, accel: np.ndarray, dt: float, eps: float) -> tuple:
    """One step of `ActionTokenizer.detokenize` on arrays: (x, y, yaw, v) → the next (x, y, yaw, v)."""
    x, y, yaw, v = state
    v_next = np.maximum(0.0, v + accel * dt)
    v_mid = 0.5 * (v + v_next)
    dyaw = kappa * dt * np.maximum(v_mid, eps)
    heading = yaw + 0.5 * dyaw
    return (x + v_mid * dt * np.cos(heading), y + v_mid * dt * np.sin(heading), wrap(yaw + dyaw), v_next)


def rollout(tok: ActionTokenizer, tokens: np.ndarray, v0: float) -> np.ndarray:
    """[T+1, 4] states (x, y, yaw, v) from the origin at speed v0 through `tokens` [T]."""
    kc, ac = tok.token_centres()
    st = (0.0, 0.0, 0.0, max(float(v0), 0.0))
    out = [st]
    for a in np.asarray(tokens):
        st = integrate(st, kc[a], ac[a], tok.dt, tok.spec.eps_speed)
        out.append(st)
    return np.array(out, np.float64)


def candidate_actions(scene_id: str, tokens: np.ndarray, n_kappa: int, n_accel: int, k: int, seed: int,
                      near: int = 3) -> np.ndarray:
    """[T, k] int64 candidate actions for the states before each logged token [T]: half of them
    (rounded down) drawn from the tokens within `near` curvature bins and `near` acceleration
    bins of the logged one (where the policy's mass lies), the rest uniformly from all the other
    tokens; distinct, never the logged token itself. Drawn from `seed` and the scene's id, so
    that a scene gets the same candidates whichever chunk or order it is built in."""
    rng = np.random.default_rng((seed, zlib.crc32(scene_id.encode())))
    n = n_kappa * n_accel
    k = min(k, n - 1)
    ik, ia = np.divmod(np.arange(n), n_accel)
    out = np.empty((len(tokens), k), np.int64)
    for t, a in enumerate(np.asarray(tokens)):
        others = np.arange(n) != a
        local = others & (np.abs(ik - a // n_accel) <= near) & (np.abs(ia - a % n_accel) <= near)
        pick = rng.permutation(np.flatnonzero(local))[: k // 2]
        rest = others.copy()
        rest[pick] = False
        out[t] = np.concatenate([pick, rng.permutation(np.flatnonzero(rest))[: k - len(pick)]])
    return out


def deltas(sample, tokens: np.ndarray, candidates: np.ndarray, tok: ActionTokenizer, gamma: float, n_step: int,
           cfg: RewardConfig = RewardConfig()) -> np.ndarray:
    """Δ(ctx_t, a) [T, K] for the logged tokens [T] of `sample` and candidates [T, K] (module
    docstring): the n-step discounted reward difference of taking a at step t, then the logged
    tokens, against the logged tokens."""
    tokens, candidates = np.asarray(tokens), np.asarray(candidates)
    T, K = candidates.shape
    kc, ac = tok.token_centres()
    states = rollout(tok, tokens, float(sample.history[-1, 3]))  # [T+1,4]
    fitted = states[1:, :3]  # [T,3] poses of the logged tokens
    # trajs[t, k] = the logged poses, with steps t … t+n−1 taken by the detour from step t.
    trajs = np.broadcast_to(fitted, (T, K, T, 3)).copy()
    window = np.zeros((T, K, T), bool)
    for t in range(T):
        st = tuple(np.full(K, c) for c in states[t])
        for j in range(t, min(T, t + n_step)):
            a = candidates[t] if j == t else np.full(K, tokens[j])
            st = integrate(st, kc[a], ac[a], tok.dt, tok.spec.eps_speed)
            trajs[t, :, j] = np.stack(st[:3], -1)
            window[t, :, j] = True
    r_cf = _window_rewards(trajs, window, sample, cfg)  # [T,K,T], 0 outside the window
    r_fit = _window_rewards(fitted[None], np.ones((1, T), bool), sample, cfg)[0]  # [T]
    disc = np.zeros((T, T))
    for t in range(T):
        for j in range(t, min(T, t + n_step)):
            disc[t, j] = gamma ** (j - t)
    return ((r_cf - r_fit[None, None]) * window * disc[:, None]).sum(-1).astype(np.float32)


def _window_rewards(trajs: np.ndarray, window: np.ndarray, sample, cfg: RewardConfig) -> np.ndarray:
    """dap_train.train.rewards.step_rewards' reward of trajectories [..., T, 3], computed at the poses
    where `window` [..., T] is set (the geometry is the costly part), 0 elsewhere."""
    r = np.zeros(window.shape)
    pts = trajs[window]  # [P,3]
    if not len(pts):
        return r
    d_ctr = distance_to_polylines(pts[:, :2], [ln.centre for ln in sample.lanes])
    d_clr = clearance_at(pts, np.nonzero(window)[-1], sample, cfg.sigma_clr if cfg.clr_saturate else None)
    k = kinematics(trajs, sample.dt_s, *history_rates(sample))
    v_ref = np.broadcast_to(reference_speed(sample), window.shape)[window]
    r[window] = combine(d_ctr, d_clr, {n: k[n][window] for n in ("v", "da", "alpha")}, cfg, v_ref)["reward"]
    return r
