"""Confidence intervals for the test-set metrics of paper §VII (Tables III and IV).

Success is a count of Bernoulli outcomes over episodes, so its interval is Wilson's score
interval. Classification accuracy and the A* ratio are means of per-episode values whose
steps are correlated within an episode, so their intervals come from a percentile bootstrap
over episodes (the episode is the independent unit). Across training seeds, where each
seed gives one number, :func:`seed_interval` is Student's t interval of the mean.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from statistics import NormalDist

import numpy as np

__all__ = ["bootstrap_interval", "rank_correlation_interval", "seed_interval", "wilson_interval"]


def _check_confidence(confidence: float) -> None:
    if isinstance(confidence, bool) or not isinstance(confidence, (int, float)):
        raise TypeError(f"confidence must be a float in (0, 1), got {confidence!r}")
    if not 0.0 < float(confidence) < 1.0:
        raise ValueError(f"confidence must lie in the open interval (0, 1), got {confidence!r}")


def _z_score(confidence: float) -> float:
    """Two-sided standard-normal quantile: P(|Z| <= z) = confidence."""
    return NormalDist().inv_cdf(0.5 + confidence / 2.0)


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion.

    Args:
        successes: number of successes ``k``, ``0 <= k <= n``.
        trials: number of trials ``n >= 1``.
        confidence: two-sided coverage, e.g. 0.95.

    Returns:
        ``(low, high)`` as fractions in ``[0, 1]``. With ``p = k / n`` and ``z`` the normal
        quantile, the centre is ``(p + z²/2n) / (1 + z²/n)`` and the half-width
        ``z / (1 + z²/n) · sqrt(p(1 - p)/n + z²/4n²)``.

    >>> low, high = wilson_interval(8, 10)
    >>> round(low, 4), round(high, 4)
    (0.4902, 0.9433)
    """
    for name, value in (("successes", successes), ("trials", trials)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise TypeError(f"{name} must be an int, got {value!r}")
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must lie in [0, trials={trials}], got {successes}")
    _check_confidence(confidence)
    n = float(trials)
    p = successes / n
    z = _z_score(float(confidence))
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2.0 * n)) / denom
    half = z / denom * math.sqrt(p * (1.0 - p) / n + z2 / (4.0 * n * n))
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return low, high


def bootstrap_interval(
    values: Sequence[float] | np.ndarray,
    weights: Sequence[float] | np.ndarray | None = None,
    confidence: float = 0.95,
    n_resamples: int = 2000,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile-bootstrap interval of a (weighted) mean, resampling the items with replacement.

    Args:
        values: ``[n]`` per-item values (e.g. per-episode accuracy); NaN items are dropped
            together with their weights.
        weights: optional ``[n]`` non-negative weights; the statistic is
            ``sum(w·v) / sum(w)`` (with weights = steps this is the step-pooled accuracy).
        confidence: two-sided coverage.
        n_resamples: number of bootstrap resamples.
        seed: seed of the resampling generator, so the interval is reproducible.

    Returns:
        ``(low, high)``; ``(nan, nan)`` when no finite value is left, ``(m, m)`` for one item.

    >>> bootstrap_interval([1.0, 1.0, 1.0])
    (1.0, 1.0)
    >>> low, high = bootstrap_interval([0.0, 1.0] * 50)
    >>> 0.38 < low < 0.5 < high < 0.62
    True
    """
    _check_confidence(confidence)
    if isinstance(n_resamples, bool) or not isinstance(n_resamples, int) or n_resamples < 1:
        raise ValueError(f"n_resamples must be an int >= 1, got {n_resamples!r}")
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    w = np.ones_like(v) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape != v.shape:
        raise ValueError(f"weights must have the shape of values {v.shape}, got {w.shape}")
    if np.any(w < 0) or not np.all(np.isfinite(w)):
        raise ValueError("weights must be finite and non-negative")
    keep = np.isfinite(v)
    v, w = v[keep], w[keep]
    if v.size == 0 or w.sum() <= 0:
        return math.nan, math.nan
    if v.size == 1 or np.all(v == v[0]):
        m = float(v[0])
        return m, m
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, v.size, size=(n_resamples, v.size))
    ws = w[idx]
    total = ws.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        stats = (ws * v[idx]).sum(axis=1) / total
    stats = stats[total > 0]
    alpha = (1.0 - float(confidence)) / 2.0
    low, high = np.quantile(stats, [alpha, 1.0 - alpha])
    return float(low), float(high)


def seed_interval(
    values: Sequence[float] | np.ndarray,
    confidence: float = 0.95,
    bounds: tuple[float, float] | None = None,
) -> tuple[float, float, float]:
    """Mean over seeds and Student's t interval: ``mean ± t_{n−1} · s / √n``.

    Args:
        values: ``[n]`` one figure per training seed; NaN entries are dropped.
        confidence: two-sided coverage.
        bounds: ``(low, high)`` the range the figure can take (e.g. ``(0, 100)`` for a rate
            in %): the symmetric t interval is clipped to it (with 3 seeds it often leaves
            it); ``None`` leaves it as is.

    Returns:
        ``(mean, low, high)``; ``(m, nan, nan)`` for one value (no spread to estimate from),
        ``(nan, nan, nan)`` for none.

    >>> mean, low, high = seed_interval([1.0, 2.0, 3.0, 4.0, 5.0])  # t_{0.975,4} = 2.7764
    >>> mean, round(low, 4), round(high, 4)  # 3 ± 2.7764 · 1.5811 / √5
    (3.0, 1.0368, 4.9632)
    """
    _check_confidence(confidence)
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(v.mean())
    if v.size == 1:
        return mean, math.nan, math.nan
    from scipy.stats import t

    half = float(t.ppf(0.5 + confidence / 2.0, v.size - 1)) * float(v.std(ddof=1)) / math.sqrt(v.size)
    low, high = mean - half, mean + half
    if bounds is not None:
        floor, ceiling = (float(x) for x in bounds)
        if not floor <= ceiling:
            raise ValueError(f"bounds must be (low, high) with low <= high, got {bounds!r}")
        low, high = min(max(low, floor), ceiling), max(min(high, ceiling), floor)
    return mean, low, high


def _tau_b(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Kendall's τ_b of each row pair of x, y [M, n] (ties as in scipy's ``kendalltau``)."""
    # by comparison, not by the sign of a difference: inf − inf is a tie, not NaN
    sx = (x[:, :, None] > x[:, None, :]).astype(np.float64) - (x[:, :, None] < x[:, None, :])
    sy = (y[:, :, None] > y[:, None, :]).astype(np.float64) - (y[:, :, None] < y[:, None, :])
    num = (sx * sy).sum(axis=(1, 2))
    den = np.sqrt((sx * sx).sum(axis=(1, 2)) * (sy * sy).sum(axis=(1, 2)))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), np.nan)


def _spearman(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Spearman's ρ of each row pair of x, y [M, n]: Pearson's r of the average ranks."""
    from scipy.stats import rankdata

    rx, ry = rankdata(x, axis=1), rankdata(y, axis=1)
    rx -= rx.mean(axis=1, keepdims=True)
    ry -= ry.mean(axis=1, keepdims=True)
    den = np.sqrt((rx * rx).sum(axis=1) * (ry * ry).sum(axis=1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, (rx * ry).sum(axis=1) / np.where(den > 0, den, 1.0), np.nan)


def rank_correlation_interval(
    x: Sequence[float] | np.ndarray,
    y: Sequence[float] | np.ndarray,
    method: str = "spearman",
    confidence: float = 0.95,
    n_resamples: int = 2000,
    seed: int = 0,
    strata: Sequence | np.ndarray | None = None,
) -> tuple[float, float, float, int]:
    """A rank correlation of paired items and its percentile-bootstrap interval.

    Args:
        x, y: ``[n]`` paired values (e.g. one measure and one test success per trained run);
            a pair with a NaN in either is dropped; ``±inf`` ranks as the extreme it is.
        method: ``"spearman"`` (ρ) or ``"kendall"`` (τ_b).
        confidence: two-sided coverage of the interval.
        n_resamples: bootstrap resamples of the pairs (with replacement); resamples whose
            x or y is constant (no correlation defined) are left out of the percentiles.
        seed: seeds the resampling (``numpy.random.default_rng(seed)``).
        strata: ``[n]`` labels (e.g. each run's architecture), or ``None``. Given, the
            coefficient is computed *within* each stratum and the estimate is their mean
            weighted by each stratum's number of pairs; a stratum with fewer than 3 pairs or
            a constant x or y has no coefficient and is left out (its pairs not counted in
            ``n``). The bootstrap resamples pairs within each stratum, so the interval is of
            that weighted mean. This removes what differs *between* strata: two strata
            whose pooled pairs trend down can each trend up (Simpson's paradox).

    Returns:
        ``(estimate, low, high, n)``: the coefficient on all pairs, the interval, and the number
        of pairs used; NaN where fewer than 3 pairs remain or x or y is constant.

    >>> rho, lo, hi, n = rank_correlation_interval([1, 2, 3, 4, 5], [2, 1, 4, 3, 5])
    >>> round(rho, 3), n
    (0.8, 5)
    >>> rank_correlation_interval([1, 2, 3, 4], [4, 3, 2, 1], method="kendall")[0]
    -1.0
    >>> x, y = [1, 2, 3, 11, 12, 13], [10, 11, 12, 0, 1, 2]
    >>> round(rank_correlation_interval(x, y)[0], 3)  # pooled: down
    -0.543
    >>> rank_correlation_interval(x, y, strata=["a"] * 3 + ["b"] * 3)[:3]  # within each: up
    (1.0, 1.0, 1.0)
    """
    if method not in ("spearman", "kendall"):
        raise ValueError(f"method must be 'spearman' or 'kendall', got {method!r}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence!r}")
    if isinstance(n_resamples, bool) or not isinstance(n_resamples, int) or n_resamples < 1:
        raise ValueError(f"n_resamples must be an int >= 1, got {n_resamples!r}")
    xa = np.asarray(x, dtype=np.float64).ravel()
    ya = np.asarray(y, dtype=np.float64).ravel()
    if xa.shape != ya.shape:
        raise ValueError(f"x and y must pair up, got {xa.size} and {ya.size} values")
    keep = ~(np.isnan(xa) | np.isnan(ya))
    stat = _spearman if method == "spearman" else _tau_b
    if strata is not None:
        labels = np.asarray(strata, dtype=object).ravel()
        if labels.shape != xa.shape:
            raise ValueError(f"strata must label every pair, got {labels.size} labels for {xa.size} pairs")
        return _stratified(stat, xa[keep], ya[keep], labels[keep], confidence, n_resamples, seed)
    xa, ya = xa[keep], ya[keep]
    n = int(xa.size)
    if n < 3:
        return math.nan, math.nan, math.nan, n
    est = float(stat(xa[None], ya[None])[0])
    if math.isnan(est):
        return est, math.nan, math.nan, n
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(n_resamples, n))
    chunk = max(1, 2_000_000 // (n * n))  # bounds the τ_b sign matrices' memory
    boot = np.concatenate([stat(xa[idx[i : i + chunk]], ya[idx[i : i + chunk]])
                           for i in range(0, n_resamples, chunk)])
    boot = boot[np.isfinite(boot)]
    if boot.size == 0:
        return est, math.nan, math.nan, n
    alpha = (1.0 - confidence) / 2.0
    return est, float(np.quantile(boot, alpha)), float(np.quantile(boot, 1.0 - alpha)), n


def _stratified(stat, xa: np.ndarray, ya: np.ndarray, labels: np.ndarray, confidence: float,
                n_resamples: int, seed: int) -> tuple[float, float, float, int]:
    """The pair-weighted mean of ``stat`` within each stratum, and its bootstrap interval
    (pairs resampled within each stratum; see :func:`rank_correlation_interval`)."""
    rng = np.random.default_rng(seed)
    estimates, weights, boots = [], [], []
    for label in sorted(set(labels.tolist()), key=str):  # a fixed order: the draws are seeded
        xs, ys = xa[labels == label], ya[labels == label]
        k = int(xs.size)
        if k < 3:
            continue
        est = float(stat(xs[None], ys[None])[0])
        if math.isnan(est):
            continue
        idx = rng.integers(0, k, size=(n_resamples, k))
        estimates.append(est)
        weights.append(k)
        boots.append(stat(xs[idx], ys[idx]))
    n = int(sum(weights))
    if not estimates:
        return math.nan, math.nan, math.nan, n
    w = np.asarray(weights, dtype=np.float64)
    est = float(np.dot(w, estimates) / w.sum())
    boot = np.stack(boots, axis=1)  # [n_resamples, strata]; NaN where a resample is constant
    finite = np.isfinite(boot)
    wf = np.where(finite, w[None], 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (np.where(finite, boot, 0.0) * wf).sum(axis=1) / wf.sum(axis=1)  # a resample's strata with a coefficient
    mean = mean[np.isfinite(mean)]
    if mean.size == 0:
        return est, math.nan, math.nan, n
    alpha = (1.0 - confidence) / 2.0
    return est, float(np.quantile(mean, alpha)), float(np.quantile(mean, 1.0 - alpha)), n
