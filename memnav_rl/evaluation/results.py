"""The results table of an evaluation: one row per episode, aggregated as in the paper.

:class:`EvalResult` holds the episode rows written by
:func:`~memnav_rl.evaluation.metrics.evaluate` and aggregates them per map type as in
Tables III–IV (Wilson interval on success, a bootstrap over episodes on classification
accuracy and on the A* ratio) and per obstacle length as in Fig. 5; it writes CSV and
markdown. :func:`comparison_markdown` sets our numbers beside the paper's.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from memnav_rl._checks import _fmt_ci, _nanmean
from memnav_rl.evaluation.confidence import bootstrap_interval, wilson_interval
from memnav_rl.evaluation.paper_tables import ARCH_NAMES, KIND_NAMES, PAPER_RESULTS

__all__ = [
    "EPISODE_FIELDS",
    "EvalResult",
    "Trajectory",
    "comparison_markdown",
    "write_rows_csv",
]

#: Columns of one episode row, in CSV order.
EPISODE_FIELDS: tuple[str, ...] = (
    "index",
    "kind",
    "length",
    "orientation",
    "width",
    "success",
    "collision",
    "truncated",
    "steps",
    "expert_steps",
    "expert_success",
    "agree_steps",
    "class_accuracy",
    "astar_ratio",
)
_INT_FIELDS = ("index", "length", "orientation", "width", "steps", "expert_steps", "agree_steps")
_BOOL_FIELDS = ("success", "collision", "truncated", "expert_success")
_FLOAT_FIELDS = ("class_accuracy", "astar_ratio")
# How a printed accuracy is weighted, by the ``accuracy`` argument of EvalResult.table.
_WEIGHTING_NAMES = {"episode": "mean of episodes", "step": "steps pooled"}

# Expert path lengths already measured: (MapSpec, max_steps) -> (steps, success).


@dataclass(frozen=True)
class Trajectory:
    """The path one episode drove, for pictures.

    Attributes:
        positions: ``[T + 1, 2]`` int64 ``(row, col)`` cells, the start first.
        actions: ``[T]`` int64 actions of the policy.
        expert_actions: ``[T]`` int64 labels of the expert for the same history.
        expert_reachable: ``[T]`` bool, whether the expert had a path to the goal at each
            step (the steps that count toward accuracy); ``None`` when not recorded.
    """

    positions: np.ndarray
    actions: np.ndarray
    expert_actions: np.ndarray
    expert_reachable: np.ndarray | None = None


def _accuracies(episodes: Sequence[Mapping[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """Per-episode ``class_accuracy`` and its weight in the step-pooled accuracy.

    The weight is ``scored_steps`` (the steps that counted); rows read from CSV or written
    by hand may lack it and weigh ``steps``, the same number on the grid's maps, where the
    expert always has a path. Episodes whose accuracy is NaN (no step counted) get weight 0.
    """
    acc = np.array([e["class_accuracy"] for e in episodes], dtype=np.float64)
    w = np.array([e.get("scored_steps", e["steps"]) for e in episodes], dtype=np.float64)
    w[np.isnan(acc)] = 0.0
    return acc, w


def _pooled(acc: np.ndarray, weights: np.ndarray) -> float:
    """``accuracy_steps``: ``sum(w * acc) / sum(w)`` over the episodes that counted."""
    keep = weights > 0
    return float(np.average(acc[keep], weights=weights[keep])) if keep.any() else math.nan


@dataclass
class EvalResult:
    """Episode rows of one evaluation and their aggregates (paper Tables III–IV, Fig. 5).

    Attributes:
        episodes: one dict per episode with the keys of :data:`EPISODE_FIELDS`, in the
            order of the maps evaluated.
        trajectories: one :class:`Trajectory` per episode (same order); empty when the
            result was read back from CSV.
        max_steps: the step limit the episodes ran under.
        label: optional name of what was evaluated (an architecture, ``"expert"``).

    >>> rows = [dict(index=0, kind="cul_de_sac", length=3, orientation=0, width=1,
    ...              success=True, collision=False, truncated=False, steps=12,
    ...              expert_steps=12, expert_success=True, agree_steps=12,
    ...              class_accuracy=1.0, astar_ratio=1.0)]
    >>> result = EvalResult(rows, max_steps=200)
    >>> row = result.table()[0]
    >>> row["map_type"], row["success_pct"], row["class_acc_pct"], row["astar_ratio"]
    ('Cul-de-sac', 100.0, 100.0, 1.0)
    """

    episodes: list[dict[str, Any]]
    max_steps: int
    trajectories: list[Trajectory] = field(default_factory=list)
    label: str | None = None

    def __len__(self) -> int:
        return len(self.episodes)

    def kinds(self) -> list[str]:
        """Map kinds present, in the paper's row order (Parallel Walls, then Cul-de-sac)."""
        present = {e["kind"] for e in self.episodes}
        return [k for k in KIND_NAMES if k in present]

    def table(
        self,
        confidence: float = 0.95,
        accuracy: str = "episode",
        n_resamples: int = 2000,
        seed: int = 0,
    ) -> list[dict[str, Any]]:
        """The paper's per-map-type table: one row per obstacle kind.

        Args:
            confidence: coverage of the intervals.
            accuracy: the weighting of ``class_acc_pct``: ``"episode"`` (mean of
                per-episode accuracies, each map weighs the same; ``accuracy_episodes``)
                or ``"step"`` (the counted steps of all episodes pooled, long episodes
                weigh more; ``accuracy_steps``).
            n_resamples, seed: of the episode bootstrap.

        Returns:
            Rows (Parallel Walls first) with ``kind``, ``map_type``, ``episodes``,
            ``successes``, ``success_pct`` and ``success_pct_ci`` (Wilson, percent),
            ``class_acc_pct`` and ``class_acc_pct_ci`` (bootstrap over episodes, percent,
            weighted as ``accuracy`` says), ``accuracy_episodes_pct`` and
            ``accuracy_steps_pct`` (both weightings, percent),
            ``astar_ratio`` (mean over successful episodes; NaN if none) and
            ``astar_ratio_ci`` (bootstrap over them).
        """
        if accuracy not in ("episode", "step"):
            raise ValueError(f"accuracy must be 'episode' or 'step', got {accuracy!r}")
        rows = []
        for kind in self.kinds():
            eps = [e for e in self.episodes if e["kind"] == kind]
            n = len(eps)
            k = sum(bool(e["success"]) for e in eps)
            lo, hi = wilson_interval(k, n, confidence)
            acc, weights = _accuracies(eps)
            by_episode, by_step = _nanmean(acc), _pooled(acc, weights)
            w = None if accuracy == "episode" else weights
            acc_mean = by_episode if accuracy == "episode" else by_step
            acc_lo, acc_hi = bootstrap_interval(acc, w, confidence, n_resamples, seed)
            ratios = np.array([e["astar_ratio"] for e in eps], dtype=np.float64)
            ratio_mean = _nanmean(ratios)
            r_lo, r_hi = bootstrap_interval(ratios, None, confidence, n_resamples, seed)
            rows.append(
                {
                    "kind": kind,
                    "map_type": KIND_NAMES[kind],
                    "episodes": n,
                    "successes": k,
                    "success_pct": 100.0 * k / n,
                    "success_pct_ci": (100.0 * lo, 100.0 * hi),
                    "class_acc_pct": 100.0 * acc_mean,
                    "class_acc_pct_ci": (100.0 * acc_lo, 100.0 * acc_hi),
                    "accuracy_episodes_pct": 100.0 * by_episode,
                    "accuracy_steps_pct": 100.0 * by_step,
                    "astar_ratio": ratio_mean,
                    "astar_ratio_ci": (r_lo, r_hi),
                }
            )
        return rows

    def by_length(self, kind: str | None = None) -> list[dict[str, Any]]:
        """Aggregates per obstacle length (paper Fig. 5), sorted by length.

        Args:
            kind: only this obstacle kind (``"cul_de_sac"`` / ``"parallel_walls"``), or
                ``None`` for both together.

        Returns:
            Rows with ``length``, ``kind`` (``"all"`` when pooled), ``episodes``,
            ``success_pct``, ``class_acc_pct`` (mean of per-episode accuracies, also as
            ``accuracy_episodes_pct``), ``accuracy_steps_pct`` (the counted steps pooled)
            and ``astar_ratio`` (mean over successful episodes, NaN if none).

        >>> rows = [dict(kind="cul_de_sac", length=20, success=False, steps=9,
        ...              class_accuracy=0.5, astar_ratio=float("nan")),
        ...         dict(kind="parallel_walls", length=20, success=True, steps=8,
        ...              class_accuracy=1.0, astar_ratio=1.0)]
        >>> EvalResult(rows, max_steps=500).by_length()[0]["class_acc_pct"]
        75.0
        """
        if kind is not None and kind not in KIND_NAMES:
            raise ValueError(f"kind must be None or one of {sorted(KIND_NAMES)}, got {kind!r}")
        eps = [e for e in self.episodes if kind is None or e["kind"] == kind]
        out = []
        for length in sorted({int(e["length"]) for e in eps}):
            group = [e for e in eps if int(e["length"]) == length]
            acc, weights = _accuracies(group)
            out.append(
                {
                    "length": length,
                    "kind": kind or "all",
                    "episodes": len(group),
                    "success_pct": 100.0 * sum(bool(e["success"]) for e in group) / len(group),
                    "class_acc_pct": 100.0 * _nanmean(acc),
                    "accuracy_episodes_pct": 100.0 * _nanmean(acc),
                    "accuracy_steps_pct": 100.0 * _pooled(acc, weights),
                    "astar_ratio": _nanmean(e["astar_ratio"] for e in group),
                }
            )
        return out

    def to_markdown(self, confidence: float = 0.95, accuracy: str = "episode") -> str:
        """The per-map-type table as GitHub markdown, intervals in brackets.

        The accuracy column's header names its weighting (``accuracy``, as in :meth:`table`).

        >>> rows = [dict(kind="parallel_walls", length=3, success=True, steps=8,
        ...              class_accuracy=1.0, astar_ratio=1.0)]
        >>> print(EvalResult(rows, max_steps=200).to_markdown().splitlines()[2])
        | Parallel Walls | 1 | 100.0 [20.7, 100.0] | 100.0 [100.0, 100.0] | 1.000 [1.000, 1.000] |
        """
        pct = round(100 * confidence)
        weighting = _WEIGHTING_NAMES.get(accuracy, accuracy)
        lines = [
            f"| Map Type | Episodes | Success (%) [{pct}% CI] "
            f"| Class. Acc, {weighting} (%) [{pct}% CI] "
            f"| A* Ratio [{pct}% CI] |",
            "|---|---|---|---|---|",
        ]
        for row in self.table(confidence, accuracy):
            lines.append(
                f"| {row['map_type']} | {row['episodes']} "
                f"| {_fmt_pct(row['success_pct'], row['success_pct_ci'])} "
                f"| {_fmt_pct(row['class_acc_pct'], row['class_acc_pct_ci'])} "
                f"| {_fmt_ratio(row['astar_ratio'], row['astar_ratio_ci'])} |"
            )
        return "\n".join(lines)

    def to_csv(self, path: str | os.PathLike, extra: Mapping[str, Any] | None = None) -> Path:
        """Write the episode rows (columns :data:`EPISODE_FIELDS`, after ``extra``'s keys).

        ``extra`` adds constant columns, e.g. ``{"arch": "dnc", "test_set": "extrap"}``.
        ``scored_steps`` is not a column: on the grid maps of
        :class:`~memnav_rl.envs.MapSpec` the expert always has a path, so it equals
        ``steps``, which rows read back weigh by.
        """
        extra = dict(extra or {})
        if self.label is not None:
            extra.setdefault("label", self.label)
        rows = [{**extra, **{k: e.get(k, "") for k in EPISODE_FIELDS}} for e in self.episodes]
        return write_rows_csv(rows, path, fieldnames=[*extra, *EPISODE_FIELDS])

    @classmethod
    def from_csv(
        cls, path: str | os.PathLike, max_steps: int, label: str | None = None
    ) -> EvalResult:
        """Read episode rows written by :meth:`to_csv` back (without trajectories)."""
        with open(path, newline="") as fh:
            raw = list(csv.DictReader(fh))
        missing = [k for k in ("kind", "length", "success", "steps") if raw and k not in raw[0]]
        if missing:
            raise ValueError(f"CSV {str(path)!r} lacks the episode columns {missing}")
        episodes = []
        for r in raw:
            e: dict[str, Any] = dict(r)
            for k in _INT_FIELDS:
                if r.get(k, "") != "":
                    e[k] = int(r[k])
            for k in _BOOL_FIELDS:
                if r.get(k, "") != "":
                    e[k] = r[k] == "True"
            for k in _FLOAT_FIELDS:
                if r.get(k, "") != "":
                    e[k] = float(r[k])
            episodes.append(e)
        return cls(episodes, max_steps=max_steps, label=label)


def _fmt_pct(value: float, ci: tuple[float, float]) -> str:
    return _fmt_ci(value, ci, 1)


def _fmt_ratio(value: float, ci: tuple[float, float]) -> str:
    return _fmt_ci(value, ci, 3)


def write_rows_csv(
    rows: Sequence[Mapping[str, Any]],
    path: str | os.PathLike,
    fieldnames: Sequence[str] | None = None,
) -> Path:
    """Write dict rows as CSV (tuples such as intervals become two ``_low``/``_high`` columns).

    >>> import tempfile, os
    >>> p = write_rows_csv([{"a": 1, "ci": (0.5, 2.0)}], os.path.join(tempfile.mkdtemp(), "t.csv"))
    >>> open(p).read().splitlines()
    ['a,ci_low,ci_high', '1,0.5,2.0']
    """
    flat = []
    for row in rows:
        out: dict[str, Any] = {}
        for k, v in row.items():
            if isinstance(v, tuple) and len(v) == 2:
                out[f"{k}_low"], out[f"{k}_high"] = v
            else:
                out[k] = v
        flat.append(out)
    if fieldnames is None:
        names: list[str] = []
        for row in flat:
            names.extend(k for k in row if k not in names)
    else:
        names = []
        for k in fieldnames:
            if flat and f"{k}_low" in flat[0] and k not in flat[0]:
                names.extend([f"{k}_low", f"{k}_high"])
            else:
                names.append(k)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=names, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(flat)
    return path


def comparison_markdown(
    results: Mapping[str, EvalResult],
    test_set: str | None = None,
    confidence: float = 0.95,
) -> str:
    """Our numbers beside the paper's, in the layout of Tables III–IV.

    Args:
        results: ``{label: EvalResult}``; a label that is an arch of
            :data:`~memnav_rl.evaluation.paper_tables.ARCH_NAMES`, or ``"arch:name"`` (two
            checkpoints of one arch), gets the paper's published numbers beside ours; any
            other label (``"expert"``) shows "—" there.
        test_set: ``"interp"`` or ``"extrap"`` to pick the paper table; ``None`` omits the
            paper's columns.
        confidence: coverage of our intervals.

    Returns:
        A markdown table; the paper's columns are headed "paper" and are the published
        figures of Chen et al. (2017), not results of this package.
    """
    if test_set is not None and test_set not in PAPER_RESULTS:
        raise ValueError(
            f"test_set must be None or one of {sorted(PAPER_RESULTS)}, got {test_set!r}"
        )
    paper = PAPER_RESULTS.get(test_set, {}) if test_set else {}
    if test_set:
        head = (
            "| Model | Map Type | Success % (ours) | Success % (paper) "
            f"| Class. Acc % (ours, {_WEIGHTING_NAMES['episode']}) "
            "| Class. Acc % (paper) | A* Ratio (ours) | A* Ratio (paper) |"
        )
        sep = "|---|---|---|---|---|---|---|---|"
    else:
        head = (
            f"| Model | Map Type | Success % | Class. Acc % ({_WEIGHTING_NAMES['episode']}) "
            "| A* Ratio |"
        )
        sep = "|---|---|---|---|---|"
    lines = [head, sep]
    for label, result in results.items():
        arch, _, suffix = label.partition(":")
        model = ARCH_NAMES.get(arch, arch) + (f" ({suffix})" if suffix else "")
        for row in result.table(confidence):
            ours = (
                _fmt_pct(row["success_pct"], row["success_pct_ci"]),
                _fmt_pct(row["class_acc_pct"], row["class_acc_pct_ci"]),
                _fmt_ratio(row["astar_ratio"], row["astar_ratio_ci"]),
            )
            if test_set:
                p = paper.get(arch, {}).get(row["kind"])
                theirs = (
                    (
                        f"{p['success_pct']:.1f}",
                        f"{p['class_acc_pct']:.1f}",
                        f"{p['astar_ratio']:.3f}",
                    )
                    if p
                    else ("—", "—", "—")
                )
                cells = [ours[0], theirs[0], ours[1], theirs[1], ours[2], theirs[2]]
            else:
                cells = list(ours)
            lines.append(f"| {model} | {row['map_type']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
