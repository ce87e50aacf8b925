"""κ–a action tokenizer (paper §3.1a, Eq. 2–3) and its detokenizer.

Conventions (shared with the Rust server, src/tokens/action.rs, checked on shared vectors):
- `kappa_accel(poses, dt)` is Eq. 2–3 over N poses: pair j describes the segment j → j+1, and
  the last pair copies the one before it (a_{N-1} = a_{N-2}, κ_{N-1} = κ_{N-2}).
- History: the H history poses give H tokens, A_{-H+1} … A_0, in order.
- Future (`tokenize_future`, Eq. 2–3): the T+1 poses p_0 … p_T give pairs 0 … T-1, which are
  A_1 … A_T (A_{t+1} moves the ego from p_t to p_{t+1}).
- Future training targets (`fit_future`): A_1 … A_T chosen step by step in closed loop against
  `detokenize` itself, each the token whose integrated pose lands nearest the logged one given
  where the earlier tokens left the ego. Eq. 2–3 quantises each step on its own, so its
  rounding errors add up along the horizon (3.3 m at 4 s on the test split for the exact
  tokens); the closed-loop fit keeps the tokens of the logged future within 0.4 m of it.
- `detokenize` integrates A_1 … A_T from the pose at t = 0 and the current speed.
"""
from __future__ import annotations

import bisect
import math
from typing import Sequence

import numpy as np

from dap_train.config import ActionSpec


def wrap(a: float) -> float:
    """Map an angle to (-π, π]."""
    a = math.fmod(a + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def node_speeds(poses: Sequence[Sequence[float]], dt: float) -> list[float]:
    """Finite-difference segment speeds s_t, trapezoidally smoothed onto the nodes (Eq. 2)."""
    n = len(poses)
    if n < 2:
        return [0.0] * n
    s = [math.hypot(poses[t + 1][0] - poses[t][0], poses[t + 1][1] - poses[t][1]) / dt
         for t in range(n - 1)]
    v = [s[0]] + [0.5 * (s[t - 1] + s[t]) for t in range(1, n - 1)] + [s[-1]]
    return v


def kappa_accel(poses: Sequence[Sequence[float]], dt: float, eps: float) -> list[tuple[float, float]]:
    """Eq. 2–3: (κ_t, a_t) per pose; the last pair copies the one before it."""
    n = len(poses)
    if n < 2:
        return [(0.0, 0.0)] * n
    v = node_speeds(poses, dt)
    out = []
    for t in range(n - 1):
        a = (v[t + 1] - v[t]) / dt  # Eq. 2
        v_mid = 0.5 * (v[t] + v[t + 1])
        kappa = wrap(poses[t + 1][2] - poses[t][2]) / (dt * max(v_mid, eps))  # Eq. 3
        out.append((kappa, a))
    out.append(out[-1])
    return out


class ActionTokenizer:
    """Packs (κ, a) into S = iκ·A + ia (paper Eq. 4) and back to the bin centres."""

    def __init__(self, spec: ActionSpec, dt: float):
        self.spec = spec
        self.dt = dt
        self.kappa_edges = spec.kappa_edges()
        self.kappa_centers = spec.kappa_centers()
        self.accel_centers = spec.accel_centers()
        self.n_kappa = len(self.kappa_centers)
        self.n_accel = len(self.accel_centers)

    @property
    def num_tokens(self) -> int:
        return self.n_kappa * self.n_accel

    def kappa_index(self, kappa: float) -> int:
        # Interior edges only: values beyond the grid fall into the outer bins.
        return bisect.bisect_right(self.kappa_edges[1:-1], kappa)

    def accel_index(self, a: float) -> int:
        i = math.floor((a - self.spec.accel_min) / self.spec.accel_step)
        return min(max(i, 0), self.n_accel - 1)

    def pack(self, kappa: float, a: float) -> int:
        return self.kappa_index(kappa) * self.n_accel + self.accel_index(a)  # Eq. 4

    def unpack(self, token: int) -> tuple[float, float]:
        if not 0 <= token < self.num_tokens:
            raise ValueError(f"action token {token} out of range 0..{self.num_tokens - 1}")
        return self.kappa_centers[token // self.n_accel], self.accel_centers[token % self.n_accel]

    def token_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """(κ, a) bin centres of every token [A] each, float64, in token order (S = iκ·A + ia)."""
        return (np.repeat(np.asarray(self.kappa_centers, np.float64), self.n_accel),
                np.tile(np.asarray(self.accel_centers, np.float64), self.n_kappa))

    def expected_tokens(self, logits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The "expected" decoding rule, per row of `logits` [B, A] (float32 action logits): the
        token of the mean action, pack(Σ p_S·κ_S, Σ p_S·a_S) under p = softmax(logits) in float64,
        and its margin in logit units: how far each mean sits from the nearest interior bin edge,
        over Σ p_S·|c_S − mean|, which bounds how far a logit change of at most ε moves the mean
        (ε times it, to first order). The smaller of the two; inf where both are certain."""
        l = np.asarray(logits, np.float64)
        p = np.exp(l - l.max(-1, keepdims=True))
        p /= p.sum(-1, keepdims=True)
        kc, ac = self.token_centres()
        ek, ea = p @ kc, p @ ac
        k_edges = np.asarray(self.kappa_edges[1:-1], np.float64)
        a_edges = self.spec.accel_min + self.spec.accel_step * np.arange(1, self.n_accel, dtype=np.float64)
        tokens = np.array([self.pack(float(k), float(a)) for k, a in zip(ek, ea)], np.int64)
        margins = np.full(len(l), np.inf)
        for mean, centres, edges in ((ek, kc, k_edges), (ea, ac, a_edges)):
            if not len(edges):
                continue
            dist = np.abs(mean[:, None] - edges[None]).min(1)
            spread = (p * np.abs(centres[None] - mean[:, None])).sum(1)
            with np.errstate(divide="ignore"):
                margins = np.minimum(margins, np.where(spread > 0, dist / spread, np.inf))
        return tokens, margins

    def tokenize(self, poses: Sequence[Sequence[float]]) -> list[int]:
        return [self.pack(k, a) for k, a in kappa_accel(poses, self.dt, self.spec.eps_speed)]

    def tokenize_history(self, history: Sequence[Sequence[float]]) -> list[int]:
        """A_{-H+1} … A_0 from the H history poses."""
        return self.tokenize(history)

    def tokenize_future(self, current: Sequence[float], future: Sequence[Sequence[float]]) -> list[int]:
        """A_1 … A_T from p_0 and the T future poses."""
        return self.tokenize([current, *future])[: len(future)]

    def fit_future(self, v0: float, future: Sequence[Sequence[float]], yaw_weight: float = 4.0,
                   speed_weight: float = 0.05) -> list[int]:
        """A_1 … A_T for the logged future poses (x, y, yaw[, speed]) from the origin at speed v0:
        at each step the token minimising ‖p̂ − p‖² + w_yaw·Δyaw² + w_v·Δv² of the pose that
        `detokenize` reaches from the state the earlier tokens left (same integration rule)."""
        k, a = self.token_centres()
        x = y = yaw = 0.0
        v = max(float(v0), 0.0)
        out = []
        for p in future:
            v_next = np.maximum(0.0, v + a * self.dt)
            v_mid = 0.5 * (v + v_next)
            dyaw = k * self.dt * np.maximum(v_mid, self.spec.eps_speed)
            heading = yaw + 0.5 * dyaw
            nx = x + v_mid * self.dt * np.cos(heading)
            ny = y + v_mid * self.dt * np.sin(heading)
            nyaw = yaw + dyaw
            dy = np.arctan2(np.sin(nyaw - p[2]), np.cos(nyaw - p[2]))
            err = (nx - p[0]) ** 2 + (ny - p[1]) ** 2 + yaw_weight * dy ** 2
            if len(p) > 3:
                err = err + speed_weight * (v_next - p[3]) ** 2
            j = int(np.argmin(err))  # token j = iκ·A + ia, the packing of Eq. 4
            out.append(j)
            x, y, yaw, v = float(nx[j]), float(ny[j]), wrap(float(nyaw[j])), float(v_next[j])
        return out

    def detokenize(self, tokens: Sequence[int], v0: float) -> list[dict]:
        """Integrates A_1 … A_T from the origin pose (0, 0, 0) at speed v0.

        Each step holds its bin-centre (κ, a) for dt: v_{t+1} = max(0, v_t + a·dt), the heading
        turns by κ·dt·max(v_mid, ε) (Eq. 3 inverted) and the position advances v_mid·dt along
        the mid-step heading.
        """
        x = y = yaw = 0.0
        v = max(v0, 0.0)
        out = []
        for tok in tokens:
            kappa, a = self.unpack(tok)
            v_next = max(0.0, v + a * self.dt)
            v_mid = 0.5 * (v + v_next)
            dyaw = kappa * self.dt * max(v_mid, self.spec.eps_speed)
            heading = yaw + 0.5 * dyaw
            dist = v_mid * self.dt
            x += dist * math.cos(heading)
            y += dist * math.sin(heading)
            yaw = wrap(yaw + dyaw)
            a_eff = (v_next - v) / self.dt
            out.append({"x": x, "y": y, "yaw": yaw, "speed": v_next, "curvature": kappa,
                        "acceleration": a_eff})
            v = v_next
        return out
