"""The few statistics every report of this package uses, in one place: the
"final" value of a run, trailing-mean smoothing of a curve, and the two intervals:
the 95% Student-t interval of a mean (over seeds in plots, sweeps and the paper
comparison; over episodes in evaluation) and Wilson's 95% interval of a success
rate (evaluation, from ``scipy.stats``). The interval of a rate (a column of
``RATE_COLUMNS``) is clipped to [0, 1] (``clip_rate``)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

RATE_COLUMNS = ("success_rate",)  # metrics in [0, 1], whose intervals are clipped to it


def clip_rate(low: Any, high: Any) -> tuple[Any, Any]:
    """An interval of a rate, ``low`` and ``high`` (floats or arrays), clipped to
    [0, 1] (NaN stays NaN)."""
    return np.clip(low, 0.0, 1.0), np.clip(high, 0.0, 1.0)


def tail_mean(values: Sequence[float], frac: float = 0.05) -> float:
    """Mean of the last ``frac`` of ``values`` (at least one), NaN skipped: the
    "final" value of a run (``summary.json``, sweeps)."""
    tail = [float(v) for v in list(values)[-max(1, int(len(values) * frac)) :]]
    tail = [v for v in tail if not math.isnan(v)]
    return float(np.mean(tail)) if tail else math.nan


def smooth(y: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over ``window`` points, skipping NaN."""
    out = np.full_like(y, np.nan)
    for i in range(len(y)):
        seg = y[max(0, i - window + 1) : i + 1]
        seg = seg[~np.isnan(seg)]
        if seg.size:
            out[i] = seg.mean()
    return out


def mean_and_halfwidth(ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean over runs and the half-width of its 95% Student-t interval.

    ys: ``[runs, T]`` (NaN skipped per column). Returns two ``[T]`` arrays; the
    half-width is NaN where fewer than two runs have a value."""
    from scipy.stats import t as student_t

    ys = np.asarray(ys, np.float64)
    n = np.sum(~np.isnan(ys), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0, np.nansum(ys, axis=0) / np.maximum(n, 1), np.nan)
        sq = np.nansum((ys - mean) ** 2, axis=0)
        sd = np.sqrt(sq / np.maximum(n - 1, 1))
        t = student_t.ppf(0.975, np.maximum(n - 1, 1))
        half = np.where(n > 1, t * sd / np.sqrt(np.maximum(n, 1)), np.nan)
    return mean, half


def t_interval(values: Sequence[float]) -> tuple[float, float, float]:
    """(mean, low, high): a 95% Student-t interval of the mean of ``values`` (NaN
    skipped; NaN bounds for fewer than two finite values)."""
    x = np.asarray([v for v in values if not math.isnan(v)], np.float64)
    if x.size == 0:
        return math.nan, math.nan, math.nan
    mean, half = mean_and_halfwidth(x[:, None])
    return float(mean[0]), float(mean[0] - half[0]), float(mean[0] + half[0])


def wilson_interval(successes: float, n: int) -> tuple[float, float]:
    """Wilson's 95% score interval ``(low, high)`` of a success probability from
    ``successes`` of ``n`` trials (``scipy.stats.binomtest``), within [0, 1]."""
    from scipy.stats import binomtest

    ci = binomtest(round(successes), n).proportion_ci(0.95, method="wilson")
    return float(max(0.0, ci.low)), float(min(1.0, ci.high))
