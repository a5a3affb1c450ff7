"""Argument checks and small number helpers shared by every wing of the package (private).

Each check names the argument, the value received and what is accepted, and returns the
value in its canonical Python type. Two wordings of the integer check exist because the
public errors already promise them: ``"an int >= m"`` (envs, evaluation) and ``"a
positive int"`` (trainers, planners, the DNC memory); both accept Python and numpy
integers and refuse ``bool``.

Nothing here imports the rest of the package, so any module may import it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np

_INTS = (int, np.integer)
_NUMBERS = (int, float, np.integer, np.floating)


def _is_int(value: object) -> bool:
    # bool is an int subclass; True as a count or a size is a mistake, not a 1
    return not isinstance(value, bool) and isinstance(value, _INTS)


def _int_at_least(
    name: str, value: object, minimum: int = 1, *, allow_none: bool = False
) -> int | None:
    """``int(value)`` if it is an int ``>= minimum`` (or ``None`` where allowed), else
    ``ValueError("{name} must be [None or ]an int >= {minimum}, got {value!r}")``.

    >>> _int_at_least("cell_px", 8, 2), _int_at_least("max_steps", None, allow_none=True)
    (8, None)
    """
    if allow_none and value is None:
        return None
    if not _is_int(value) or value < minimum:
        accepted = f"None or an int >= {minimum}" if allow_none else f"an int >= {minimum}"
        raise ValueError(f"{name} must be {accepted}, got {value!r}")
    return int(value)


def _positive_int(name: str, value: object) -> int:
    """``int(value)`` if it is an int ``>= 1``, else
    ``ValueError("{name} must be a positive int, got {value!r}")``.

    >>> _positive_int("num_cpus", 4)
    4
    """
    if not _is_int(value) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return int(value)


def _positive_float(name: str, value: object) -> float:
    """``float(value)`` if it is a finite real number ``> 0`` (not a bool), else
    ``ValueError("{name} must be a positive finite number, got {value!r}")``.

    >>> _positive_float("dt", 1)
    1.0
    """
    if isinstance(value, bool) or not isinstance(value, _NUMBERS) or not (
        math.isfinite(value) and value > 0
    ):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return float(value)


def _as_numpy(values: Any) -> np.ndarray:
    """A numpy view of an array, a nested list or a (detached, host) tensor."""
    if hasattr(values, "detach"):
        values = values.detach().cpu().numpy()
    return np.asarray(values)


def _as_labels(
    name: str, values: Any, n: int, num_classes: int, *, match: str = "features"
) -> np.ndarray:
    """``[n]`` int64 class labels in ``0..num_classes - 1``, checked.

    Shape ``[n]`` (``match`` names the array whose rows they label), an integer dtype (not
    bool), every value a class index: otherwise ``ValueError`` (shape, range) or
    ``TypeError`` (dtype) naming ``name``.

    >>> _as_labels("labels", [0, 2, 1], 3, 3).tolist()
    [0, 2, 1]
    """
    arr = _as_numpy(values)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape [N] = ({n},) to match {match}, got {arr.shape}")
    if arr.dtype == np.bool_ or not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"{name} must be integers in 0..{num_classes - 1}, got dtype {arr.dtype}")
    if arr.size and (arr.min() < 0 or arr.max() >= num_classes):
        raise ValueError(
            f"{name} must lie in 0..{num_classes - 1} (one per class name), "
            f"got values from {arr.min()} to {arr.max()}"
        )
    return arr.astype(np.int64)


def _as_signs(name: str, values: Any, n: int, *, match: str = "X") -> np.ndarray:
    """``[n]`` float64 binary labels, each ``-1`` or ``+1``, both present, checked.

    >>> _as_signs("y", [1, -1, 1], 3).tolist()
    [1.0, -1.0, 1.0]
    """
    arr = _as_numpy(values)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape [N] = ({n},) to match {match}, got shape {arr.shape}")
    if arr.dtype == np.bool_ or not np.issubdtype(arr.dtype, np.number):
        raise TypeError(f"{name} must hold the numbers -1 and +1, got dtype {arr.dtype}")
    classes = np.unique(arr)
    if not np.all(np.isin(classes, (-1, 1))):
        raise ValueError(f"{name} must contain only -1 and +1, got values {classes[:10].tolist()}")
    if classes.size < 2:
        raise ValueError(
            f"{name} must contain both classes -1 and +1, got only {classes.tolist()} "
            "(a one-class SVM has no separating hyperplane)"
        )
    return arr.astype(np.float64)


def _nanmean(values: Iterable[float]) -> float:
    """Mean of the values that are not NaN, in float64; NaN when none is left.

    >>> _nanmean([1.0, float("nan"), 2.0]), _nanmean([])
    (1.5, nan)
    """
    arr = np.asarray([v for v in values if not math.isnan(v)], dtype=np.float64)
    return float(arr.mean()) if arr.size else math.nan


def _fmt(value: float, digits: int, *, missing: str = "–", grouping: bool = False) -> str:
    """``value`` with ``digits`` decimals (``grouping``: thousands separated by commas);
    ``missing`` for NaN. Infinity prints as ``inf``.

    >>> _fmt(1234.5678, 1, grouping=True), _fmt(float("nan"), 2), _fmt(float("inf"), 1)
    ('1,234.6', '–', 'inf')
    """
    if math.isnan(value):
        return missing
    return f"{value:{',' if grouping else ''}.{digits}f}"


def _fmt_ci(value: float, ci: tuple[float, float], digits: int, *, missing: str = "n/a") -> str:
    """``"value [low, high]"`` with ``digits`` decimals; ``missing`` for a NaN value.

    >>> _fmt_ci(75.0, (60.25, 85.5), 1)
    '75.0 [60.2, 85.5]'
    """
    if math.isnan(value):
        return missing
    return f"{value:.{digits}f} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"
