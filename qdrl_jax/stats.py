"""Across-seed statistics: mean, interquartile mean and percentile-bootstrap confidence intervals.

Few seeds (5-10) make the mean fragile to one lucky or diverged run; the IQM (Agarwal et al.,
"Deep RL at the edge of the statistical precipice", 2021) is robust to that yet uses half the
runs, and bootstrap intervals show how little a handful of seeds can resolve. Pure numpy.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np


def iqm(x, axis: int = -1):
    """Interquartile mean: the mean of the values left after dropping floor(n/4) from each end.

    This is ``scipy.stats.trim_mean(x, 0.25)``, the definition rliable uses; for n < 4 nothing
    is dropped and it is the plain mean.
    """
    x = np.sort(np.asarray(x, dtype=np.float64), axis=axis)
    n = x.shape[axis]
    if n == 0:
        return np.float64(np.nan)
    cut = n // 4
    return np.take(x, np.arange(cut, n - cut), axis=axis).mean(axis=axis)


def bootstrap_ci(x, stat: Callable = np.mean, n_boot: int = 10_000, confidence: float = 0.95,
                 seed: int = 0) -> tuple[float, float]:
    """Percentile-bootstrap interval of ``stat`` over the 1-D sample x.

    Draws ``n_boot`` resamples of len(x) with replacement (all indices at once, from
    ``np.random.default_rng(seed).integers(0, n, (n_boot, n))``), evaluates ``stat`` on each
    and returns the (1-confidence)/2 and (1+confidence)/2 percentiles (numpy's linear
    interpolation) of those values. ``stat`` is called as ``stat(samples, axis=-1)`` on the
    [n_boot, n] resamples when it takes an ``axis`` and row by row otherwise. With one value
    the interval is that value; with none it is (nan, nan). The percentile bootstrap
    under-covers for tiny n, so read the intervals of 5 seeds as optimistic.
    """
    x = np.asarray(x, dtype=np.float64).ravel()
    n = x.size
    if n == 0:
        return (math.nan, math.nan)
    idx = np.random.default_rng(seed).integers(0, n, size=(n_boot, n))
    samples = x[idx]
    try:
        values = np.asarray(stat(samples, axis=-1), dtype=np.float64)
    except TypeError:
        values = np.array([stat(row) for row in samples], dtype=np.float64)
    return _percentile_interval(values, confidence)


def bootstrap_diff_ci(a, b, n_boot: int = 10_000, confidence: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """Percentile-bootstrap interval of mean(b) - mean(a), resampling each group on its own.

    Indices come from one ``np.random.default_rng(seed)``: first ``integers(0, len(a), (n_boot,
    len(a)))``, then the same for b. Non-finite values are dropped; an empty group gives (nan, nan).
    """
    a = np.asarray(a, dtype=np.float64).ravel()
    b = np.asarray(b, dtype=np.float64).ravel()
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    if a.size == 0 or b.size == 0:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    ia = rng.integers(0, a.size, size=(n_boot, a.size))
    ib = rng.integers(0, b.size, size=(n_boot, b.size))
    return _percentile_interval(b[ib].mean(axis=1) - a[ia].mean(axis=1), confidence)


def _percentile_interval(values, confidence: float) -> tuple[float, float]:
    """The (1-confidence)/2 and (1+confidence)/2 percentiles (numpy's linear interpolation)."""
    alpha = 100.0 * (1.0 - confidence) / 2.0
    lo, hi = np.percentile(values, [alpha, 100.0 - alpha])
    return (float(lo), float(hi))


def summarize(x, n_boot: int = 10_000, confidence: float = 0.95, seed: int = 0) -> dict:
    """mean, IQM, their bootstrap intervals, min/max and the values themselves (non-finite dropped)."""
    values = [float(v) for v in np.asarray(x, dtype=np.float64).ravel()]
    finite = np.array([v for v in values if math.isfinite(v)])
    if finite.size == 0:
        nan = math.nan
        return {"n": 0, "mean": nan, "iqm": nan, "mean_ci": [nan, nan], "iqm_ci": [nan, nan],
                "min": nan, "max": nan, "values": values}
    return {
        "n": int(finite.size),
        "mean": float(finite.mean()),
        "iqm": float(iqm(finite)),
        "mean_ci": list(bootstrap_ci(finite, np.mean, n_boot, confidence, seed)),
        "iqm_ci": list(bootstrap_ci(finite, iqm, n_boot, confidence, seed)),
        "min": float(finite.min()),
        "max": float(finite.max()),
        "values": values,
    }


def moving_average(x, window: int) -> np.ndarray:
    """Trailing mean over up to ``window`` values (shorter at the start, so no value is lost)."""
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return x
    csum = np.concatenate([[0.0], np.cumsum(x)])
    hi = np.arange(1, x.size + 1)
    lo = np.maximum(hi - window, 0)
    return (csum[hi] - csum[lo]) / (hi - lo)


def eval_figures(returns) -> dict:
    """A run's evaluations, in order, as the three figures every summary shows: the final one,
    the best, and the mean of the last 3 (one evaluation can fall far below its neighbours)."""
    r = np.asarray([x for x in returns if x is not None], dtype=np.float64)
    if r.size == 0:
        return {"final_eval_return": math.nan, "best_eval_return": math.nan, "last3_eval_return": math.nan}
    return {"final_eval_return": float(r[-1]), "best_eval_return": float(np.nanmax(r)) if np.isfinite(r).any()
            else math.nan, "last3_eval_return": float(r[-3:].mean())}
