"""Bootstrap intervals over episodes for the closed-loop tables.

An interval of a mean is the percentile interval of the mean over resampled episode sets: each
resample draws, within each stratum (the scenario family), as many episodes as the stratum
holds, with replacement, so that every resample keeps the design's episodes per family. A paired
interval resamples the per-episode differences of two planners on the same (family, seed)
episodes, so what the two share (the scene) cancels.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

N_BOOT = 10_000
LEVEL = 0.95
SEED = 0


def bootstrap_means(values: Sequence[float], strata: Sequence | None = None, n_boot: int = N_BOOT,
                    seed: int = SEED) -> np.ndarray:
    """[n_boot] means of resampled episode sets (stratified when `strata` is given)."""
    v = np.asarray(values, np.float64)
    if v.ndim != 1 or len(v) == 0:
        raise ValueError(f"bootstrap_means needs a non-empty 1-D sample, got shape {v.shape}")
    if not np.isfinite(v).all():
        raise ValueError("bootstrap_means: the sample holds NaN or infinite values")
    keys = np.zeros(len(v), int) if strata is None else np.unique(np.asarray(strata), return_inverse=True)[1]
    if len(keys) != len(v):
        raise ValueError(f"{len(v)} values but {len(keys)} strata")
    rng = np.random.default_rng(seed)
    total = np.zeros(n_boot)
    for k in np.unique(keys):
        s = v[keys == k]
        idx = rng.integers(0, len(s), size=(n_boot, len(s)))
        total += s[idx].sum(1)
    return total / len(v)


def interval(values: Sequence[float], strata: Sequence | None = None, level: float = LEVEL, n_boot: int = N_BOOT,
             seed: int = SEED) -> tuple[float, float, float]:
    """(mean, low, high): the sample mean and its percentile bootstrap interval."""
    v = np.asarray(values, np.float64)
    b = bootstrap_means(v, strata, n_boot, seed)
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(b, [a, 1.0 - a])
    return float(v.mean()), float(lo), float(hi)


def paired_interval(a: Sequence[float], b: Sequence[float], strata: Sequence | None = None, level: float = LEVEL,
                    n_boot: int = N_BOOT, seed: int = SEED) -> tuple[float, float, float]:
    """(mean of a − b, low, high) over paired episodes (a[i] and b[i] on the same episode)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired samples of different sizes: {a.shape} and {b.shape}")
    return interval(a - b, strata, level, n_boot, seed)


def resolved(lo: float, hi: float) -> bool:
    """Whether an interval of a difference excludes 0."""
    return lo > 0.0 or hi < 0.0
