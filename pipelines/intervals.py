"""Intervals for the ablation, over training seeds.

The unit of replication is the seed: one seed's value of an endpoint is its mean over the same
evaluation pairs (AP, F1), or its AUC over them. An arm's 95 % interval is the t-interval of its
per-seed values; a difference between two arms is the t-interval of the per-seed *paired*
differences (seed s of arm A against seed s of arm B: same fine-tuning data order and evaluation
pairs), with S − 1 degrees of freedom. Unlike a bootstrap over 3 seeds it does not understate the
seed variance, and against a row whose values are all 0 it can reach below 0 when the true
difference is 0. It covers the seed-to-seed variability on this evaluation set; the pairs are
fixed (the same for every arm), so pair difficulty cancels in a difference.
"""
from __future__ import annotations

import math

import numpy as np


def t95(df: int) -> float:
    """Student's t 95 % quantile: the one-sided 95 % bound of a contrast with a known direction."""
    from scipy import stats

    return float(stats.t.ppf(0.95, df))


def t975(df: int) -> float:
    """Student's t 97.5 % quantile at `df` degrees of freedom (scipy.stats), at every seed count."""
    from scipy import stats

    return float(stats.t.ppf(0.975, df))


def t_interval(values) -> tuple[float, float, float]:
    """(mean, lo, hi): the 95 % t-interval of the mean of `values` (NaNs dropped). With one value
    the interval is unbounded (NaN, NaN): one seed says nothing about seed variance."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], np.float64)
    if len(v) == 0:
        return float("nan"), float("nan"), float("nan")
    m = float(v.mean())
    if len(v) < 2:
        return m, float("nan"), float("nan")
    h = t975(len(v) - 1) * float(v.std(ddof=1)) / math.sqrt(len(v))
    return m, m - h, m + h


def paired_interval(a, b) -> tuple[float, float, float]:
    """Δ = mean(a − b) over paired seeds, with its 95 % t-interval."""
    d = [x - y for x, y in zip(a, b, strict=True) if x is not None and y is not None]
    return t_interval(d)


def spearman(x, y) -> float:
    """Spearman's ρ (scipy.stats.spearmanr: average ranks for ties); NaN when either side is constant."""
    from scipy import stats

    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    return float(stats.spearmanr(x, y).statistic)


def seeds_needed(sd_diff: float, delta: float, power: float = 0.8, alpha: float = 0.05, cap: int = 10_000,
                 sided: int = 2) -> int:
    """Seeds for a paired t-test (two-sided, or one-sided in a known direction) of a difference `delta`
    at `power`, when the per-seed paired difference has SD `sd_diff`: the smallest S with
    (t₁₋α/sided,S−1 + t_power,S−1) · sd / √S ≤ Δ."""
    import numpy as np
    from scipy import stats

    if not sd_diff > 0:
        return 2
    # the normal approximation ((z + z)·sd / Δ)² with z + z ≤ 3 bounds S from above, well within 2× + 10
    S = np.arange(2, max(3, min(cap, int(2 * (3.0 * sd_diff / delta) ** 2) + 10)) if delta > 0 else cap)
    ok = (stats.t.ppf(1 - alpha / sided, S - 1) + stats.t.ppf(power, S - 1)) * sd_diff / np.sqrt(S) <= delta
    return int(S[np.argmax(ok)]) if ok.any() else cap
