"""How the report writes an aggregate over training seeds: the mean and Student's t 95 %
interval of the mean (:func:`memnav_rl.evaluation.seed_interval`), clipped to the range the
figure can take (0–100 % for rates, ≥ 0 otherwise); and Welch's t between two sets of seeds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from memnav_rl.evaluation import seed_interval


def _fmt(mean: float, lo: float, hi: float, digits: int = 1, n: int | None = None) -> str:
    if not math.isfinite(mean):
        return "–"
    text = f"{mean:.{digits}f}"
    if math.isfinite(lo):
        text += f" [{lo:.{digits}f}, {hi:.{digits}f}]"
    return text


# The range each reported figure can take: its t interval is clipped to it.
RATE, POSITIVE = (0.0, 100.0), (0.0, math.inf)
_BOUNDS = {"success": RATE, "class_acc": RATE, "train_error_pct": RATE, "class_accuracy": RATE}


def _bounds(metric: str) -> tuple[float, float]:
    """(low, high) for a metric: 0–100 for the rates in %, else [0, ∞) (all are ≥ 0)."""
    return _BOUNDS.get(metric, POSITIVE)


def _agg(values: Sequence[float], digits: int = 1, metric: str = "") -> str:
    return _fmt(*seed_interval(values, bounds=_bounds(metric)), digits=digits)


def _welch(a: Sequence[float], b: Sequence[float]) -> float:
    from scipy.stats import ttest_ind

    if len(a) < 2 or len(b) < 2 or (np.std(a) == 0 and np.std(b) == 0):
        return math.nan
    return float(ttest_ind(a, b, equal_var=False).pvalue)
