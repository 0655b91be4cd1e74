"""Bootstrap intervals for closed-loop scores over evaluation starts and training seeds.

A score is a (seeds, starts) matrix of ratios on lane: one row per trained model (training
seed), one column per evaluation start. Both are samples: another seed trains another
model, another town has other starts. The two-level bootstrap resamples seeds and starts
independently, with replacement, and takes the mean of the resampled matrix; the 2.5 and
97.5 percentiles of those means are the 95 % interval. With one seed it reduces to the
ordinary bootstrap over starts (and says nothing about the seed spread).

A comparison of two configurations evaluated from the same starts is paired: the same
resampled seeds and starts enter both means, so the interval is the one of the difference
and a start that is hard for both does not widen it.
"""
from __future__ import annotations

import numpy as np

N_BOOT = 10_000


def _matrix(scores) -> np.ndarray:
    m = np.asarray(scores, dtype=np.float64)
    if m.ndim == 1:
        m = m[None]
    if m.ndim != 2 or m.size == 0 or not np.isfinite(m).all():
        raise ValueError(f"scores must be a non-empty finite (seeds, starts) matrix, got shape {m.shape}")
    return m


def _resampled_means(matrices: list[np.ndarray], n_boot: int, seed: int) -> list[np.ndarray]:
    """Means of each matrix over the same n_boot two-level resamples (seeds, then starts)."""
    S, N = matrices[0].shape
    rng = np.random.default_rng(seed)
    si = rng.integers(0, S, size=(n_boot, S))
    ti = rng.integers(0, N, size=(n_boot, N))
    out = []
    for m in matrices:
        # mean over the resampled (S x N) block = mean over seeds of the per-seed mean over resampled starts
        per_seed = m[:, ti].mean(axis=2)                   # (S, n_boot): seed s over start resample b
        out.append(np.take_along_axis(per_seed.T, si, axis=1).mean(axis=1))
    return out


def bootstrap_summary(scores, n_boot: int = N_BOOT, seed: int = 0) -> dict:
    """{"mean", "ci95": [lo, hi], "starts": per-start mean over seeds, "seeds": per-seed mean over
    starts} of a (seeds, starts) matrix (a 1-D array is one seed)."""
    m = _matrix(scores)
    (means,) = _resampled_means([m], n_boot, seed)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return {"mean": float(m.mean()), "ci95": [float(lo), float(hi)],
            "starts": [float(x) for x in m.mean(axis=0)], "seeds": [float(x) for x in m.mean(axis=1)]}


def paired_difference(a, b, n_boot: int = N_BOOT, seed: int = 0) -> dict:
    """Mean of a - b with its paired 95 % interval, and the verdict "below" / "above" (the
    interval excludes 0) or "tie". a and b are (seeds, starts) matrices over the same starts."""
    ma, mb = _matrix(a), _matrix(b)
    if ma.shape[1] != mb.shape[1]:
        raise ValueError(f"paired scores need the same starts, got {ma.shape[1]} and {mb.shape[1]}")
    if ma.shape[0] != mb.shape[0]:
        # seeds are not paired across configurations: compare seed means per start
        ma, mb = ma.mean(axis=0, keepdims=True), mb.mean(axis=0, keepdims=True)
    da, db = _resampled_means([ma, mb], n_boot, seed)
    lo, hi = np.percentile(da - db, [2.5, 97.5])
    verdict = "below" if hi < 0 else "above" if lo > 0 else "tie"
    return {"diff": float(ma.mean() - mb.mean()), "ci95": [float(lo), float(hi)], "verdict": verdict}


def rank_correlation(a, b) -> float:
    """Spearman's rank correlation of two equally long 1-D samples (tied values share their
    mean rank): +1 when b rises with a, -1 when it falls. NaN when either is constant."""
    x, y = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if x.shape != y.shape or x.ndim != 1 or len(x) < 2:
        raise ValueError(f"rank correlation needs two 1-D samples of the same length >= 2, got {x.shape} and {y.shape}")

    def ranks(v: np.ndarray) -> np.ndarray:
        r = np.empty(len(v))
        r[np.argsort(v, kind="stable")] = np.arange(len(v), dtype=np.float64)
        for u in np.unique(v):                      # ties: their mean rank
            r[v == u] = r[v == u].mean()
        return r

    rx, ry = ranks(x) - (len(x) - 1) / 2, ranks(y) - (len(y) - 1) / 2
    den = np.sqrt((rx ** 2).sum() * (ry ** 2).sum())
    return float((rx * ry).sum() / den) if den > 0 else float("nan")
