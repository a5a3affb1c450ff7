"""VC-dimension estimate of a network's linear readout (paper §VI, Table II).

For the features Ψ [N, D] of the last upstream layer on a data set, and one-vs-all labels
of each action, the VC dimension of the maximal-margin hyperplane is estimated as

    η_est = R²·|w₀|² = (R / Δ)²,

where R is the radius of the smallest ball enclosing all N feature vectors (shared by the
classes, `min_enclosing_ball`) and w₀ the weights of the soft-margin linear SVM (slack
penalty C = 1, `linear_svm`) separating the class from the others, with margin Δ = 1/|w₀|.
`estimate_vc` computes the per-class table; `collect_vc_dataset` records the features of a
policy along expert-driven episodes (the same data for every architecture).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from memnav_rl.evaluation.enclosing_ball import Ball, min_enclosing_ball
from memnav_rl.evaluation.svm import linear_svm

__all__ = ["ACTION_NAMES", "VCClassEstimate", "VCEstimate", "estimate_vc", "vc_table"]

ACTION_NAMES = ("down", "right", "up", "left")


@dataclass(frozen=True)
class VCClassEstimate:
    """One column of Table II: the one-vs-all SVM of one class.

    Attributes:
        name: the class name (an action, e.g. ``"down"``).
        label: the integer label of the class.
        count: number of samples of the class.
        eta: η_est = R²·|w₀|² (dimensionless).
        margin: Δ = 1/|w₀|, in feature units.
        n_support: number of support vectors.
        train_error: training error of the SVM in percent (0..100).
    """

    name: str
    label: int
    count: int
    eta: float
    margin: float
    n_support: int
    train_error: float


@dataclass(frozen=True)
class VCEstimate:
    """Table II for one model: the shared radius and one `VCClassEstimate` per class.

    Attributes:
        radius: R, radius of the smallest ball enclosing all features.
        ball: the `Ball` itself (centre, support, certificate).
        classes: per-class estimates, in label order.
        n_samples: N.
        dim: D, the feature dimension.
        C: the SVM slack penalty used.
    """

    radius: float
    ball: Ball
    classes: tuple[VCClassEstimate, ...]
    n_samples: int
    dim: int
    C: float

    def __getitem__(self, name: str) -> VCClassEstimate:
        for row in self.classes:
            if row.name == name:
                return row
        raise KeyError(f"no class {name!r}; classes are {[r.name for r in self.classes]}")

    @property
    def eta(self) -> dict[str, float]:
        """η_est per class name."""
        return {row.name: row.eta for row in self.classes}

    def rows(self, model: str = "") -> list[dict[str, Any]]:
        """One flat dict per class (for CSV): model, radius, class, count, eta, margin, ..."""
        return [
            {
                "model": model,
                "radius": self.radius,
                "class": row.name,
                "count": row.count,
                "eta_est": row.eta,
                "margin": row.margin,
                "n_support": row.n_support,
                "train_error_pct": row.train_error,
                "n_samples": self.n_samples,
                "C": self.C,
            }
            for row in self.classes
        ]

    def table(self, model: str = "model") -> str:
        """Markdown table laid out as the paper's Table II (one model)."""
        return vc_table({model: self})


def _fmt(value: float, digits: int) -> str:
    if math.isinf(value):
        return "inf"
    return f"{value:,.{digits}f}"


def vc_table(estimates: dict[str, VCEstimate]) -> str:
    """Markdown Table II for several models: ``{model name: VCEstimate}``.

    Rows: η_est, margin, nSV and training error (%) per model; columns: the classes of the
    first model; the model cell carries the radius, as in the paper.

    >>> pts = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [4.0, 0.0]])
    >>> print(vc_table({"toy": estimate_vc(pts, [0, 0, 1, 1], class_names=("a", "b"))}))
    | Model (radius) | Measure | a | b |
    |---|---|---|---|
    | toy (2.00) | η_est | 4.0 | 4.0 |
    |  | margin | 1.00 | 1.00 |
    |  | nSV | 2 | 2 |
    |  | Training Err. (%) | 0.0 | 0.0 |
    """
    if not estimates:
        raise ValueError("estimates must name at least one model, got an empty dict")
    names = [row.name for row in next(iter(estimates.values())).classes]
    lines = [
        "| Model (radius) | Measure | " + " | ".join(names) + " |",
        "|---|---|" + "---|" * len(names),
    ]
    for model, est in estimates.items():
        by_name = {row.name: row for row in est.classes}
        cells = [by_name.get(name) for name in names]

        def row(label: str, get: Any, cells: list = cells) -> str:
            values = ["absent" if cell is None else get(cell) for cell in cells]
            return f"| {label} | " + " | ".join(values) + " |"

        lines.append(row(f"{model} ({est.radius:.2f}) | η_est", lambda r: _fmt(r.eta, 1)))
        lines.append(row(" | margin", lambda r: _fmt(r.margin, 2)))
        lines.append(row(" | nSV", lambda r: str(r.n_support)))
        lines.append(row(" | Training Err. (%)", lambda r: f"{r.train_error:.1f}"))
    return "\n".join(lines)


def _as_labels(labels: Any, n: int, num_classes: int) -> np.ndarray:
    if hasattr(labels, "detach"):
        labels = labels.detach().cpu().numpy()
    arr = np.asarray(labels)
    if arr.shape != (n,):
        raise ValueError(f"labels must have shape [N] = ({n},) to match features, got {arr.shape}")
    if arr.dtype == np.bool_ or not np.issubdtype(arr.dtype, np.integer):
        raise TypeError(f"labels must be integers in 0..{num_classes - 1}, got dtype {arr.dtype}")
    if arr.size and (arr.min() < 0 or arr.max() >= num_classes):
        raise ValueError(
            f"labels must lie in 0..{num_classes - 1} (one per class name), "
            f"got values from {arr.min()} to {arr.max()}"
        )
    return arr.astype(np.int64)


def estimate_vc(
    features: Any,
    labels: Any,
    C: float = 1.0,
    class_names: Sequence[str] = ACTION_NAMES,
) -> VCEstimate:
    """η_est = R²·|w₀|² per class (one-vs-all linear SVMs) on features Ψ [N, D].

    Args:
        features: [N, D] finite real array or tensor, the last upstream layer of a network.
        labels: [N] integers in 0..K−1 (K = len(class_names)), e.g. the expert's actions.
        C: SVM slack penalty (the paper's C = 1).
        class_names: the K class names, in label order (default the four actions).

    Returns:
        `VCEstimate` with the shared radius R and per class η_est, margin, nSV and training
        error (%), printable as Table II with ``.table()``.

    Raises:
        ValueError: bad shapes or values, non-finite features, or a class with no sample
            (or every sample): one-vs-all then has no hyperplane, so the error names the class
            rather than reporting a number for it.

    >>> feats = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [4.0, 0.0]])
    >>> est = estimate_vc(feats, [0, 0, 1, 1], class_names=("near", "far"))
    >>> est.radius, round(est["near"].margin, 6), round(est["near"].eta, 6)
    (2.0, 1.0, 4.0)
    """
    names = tuple(str(name) for name in class_names)
    if len(names) < 2 or len(set(names)) != len(names):
        raise ValueError(f"class_names must be at least 2 distinct names, got {class_names!r}")
    ball = min_enclosing_ball(features)  # validates features: finite [N, D]
    x = features.detach().cpu().numpy() if hasattr(features, "detach") else features
    x = np.asarray(x, dtype=np.float64)
    n, dim = x.shape
    y = _as_labels(labels, n, len(names))
    counts = np.bincount(y, minlength=len(names))
    for label, name in enumerate(names):
        if counts[label] == 0 or counts[label] == n:
            which = "no sample" if counts[label] == 0 else "every sample"
            raise ValueError(
                f"class {name!r} (label {label}) has {which} of the N={n} in labels "
                f"(counts per class: {dict(zip(names, counts.tolist()))}); one-vs-all needs "
                "each class present and absent; drop it from class_names/labels first"
            )
    x = x - ball.center  # translation invariant; keeps the SVM QPs well conditioned
    rows = []
    for label, name in enumerate(names):
        svm = linear_svm(x, np.where(y == label, 1, -1), C=C)
        w_sq = float(svm.weights @ svm.weights)
        rows.append(
            VCClassEstimate(
                name=name,
                label=label,
                count=int(counts[label]),
                eta=ball.radius**2 * w_sq,
                margin=svm.margin,
                n_support=svm.n_support,
                train_error=100.0 * svm.train_error,
            )
        )
    return VCEstimate(
        radius=ball.radius,
        ball=ball,
        classes=tuple(rows),
        n_samples=n,
        dim=dim,
        C=float(C),
    )
