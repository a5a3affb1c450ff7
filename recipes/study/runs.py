"""The study's runs as the report reads them: one :class:`RunResult` per finished run, and
its figures per test set.

Reads ``results/<protocol>/<name>/seed<k>/`` (``run.json``, ``episodes.csv``, ``vc.csv``,
``pca.csv``, ``logs/scalars/val/success.csv``). A run's figure on a test set is the mean over
the set's draws (seeds 0, 1, 2 of the set generator); the tables, figures and verdicts
aggregate these figures over training seeds.

The underscored helpers here (``_group``, ``_order``, ``_sweep_points``, ...) are shared by
the study's modules and by no one else.
"""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .protocols import ARCHS, BEYOND_ARCHS, PROTOCOLS, run_by_key

KINDS = ("parallel_walls", "cul_de_sac")
ACTIONS = ("down", "right", "up", "left")
METRICS = ("success", "class_acc", "astar")


@dataclass
class RunResult:
    """One finished run: its status and the rows it wrote."""

    protocol: str
    name: str
    arch: str
    seed: int
    status: dict
    episodes: list[dict]
    vc: list[dict]
    curve: list[tuple[int, float]] = field(default_factory=list)
    pca: list[dict] = field(default_factory=list)
    path: Path | None = None

    @property
    def variant(self) -> dict:
        return dict(self.status.get("variant") or {})

    @property
    def overrides(self) -> tuple[str, ...]:
        """The Hydra overrides the run trained with (its ``run.json``)."""
        return tuple(self.status.get("overrides") or ())


def _read_csv(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _float(value: object) -> float:
    try:
        return float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan


def _curve(run_dir: Path) -> list[tuple[int, float]]:
    path = run_dir / "logs" / "scalars" / "val" / "success.csv"
    if not path.is_file():
        return []
    seen: dict[int, float] = {}
    with open(path, newline="") as fh:
        for row in csv.reader(fh):
            if len(row) >= 2:
                seen[int(float(row[0]))] = float(row[1])  # a resumed run may repeat a step
    return sorted(seen.items())


def load_runs(out: Path, protocols: Iterable[str] = PROTOCOLS) -> list[RunResult]:
    """Every finished run under ``out`` (``run.json`` state ``done``), in study order."""
    runs = []
    for protocol in protocols:
        base = Path(out) / protocol
        if not base.is_dir():
            continue
        for status_path in sorted(base.glob("*/seed*/run.json")):
            status = json.loads(status_path.read_text())
            if status.get("state") != "done":
                continue
            run_dir = status_path.parent
            if run_dir.is_symlink():  # an alias: this protocol's name and variant for that run
                try:
                    alias = run_by_key(f"{protocol}/{run_dir.parent.name}/{run_dir.name}")
                except KeyError:
                    continue  # a link the study no longer defines
                status = {**status, "protocol": protocol, "name": alias.name, "variant": alias.variant}
            episodes = _read_csv(run_dir / "episodes.csv")
            for e in episodes:
                e["success"] = e["success"] == "True"
                e["length"] = int(e["length"])
                e["draw"] = int(e["draw"])
                e["class_accuracy"] = _float(e["class_accuracy"])
                e["astar_ratio"] = _float(e["astar_ratio"])
            runs.append(RunResult(
                protocol, status["name"], status["arch"], int(status["seed"]), status, episodes,
                _read_csv(run_dir / "vc.csv"), _curve(run_dir), _read_csv(run_dir / "pca.csv"), run_dir,
            ))
    return runs


def _nanmean(values: Iterable[float]) -> float:
    arr = np.asarray(list(values), dtype=np.float64)
    arr = arr[np.isfinite(arr)]
    return float(arr.mean()) if arr.size else math.nan


def run_metrics(run: RunResult, test_set: str, kind: str | None, draw: int | None = None) -> dict:
    """Success %, class. accuracy % (mean over episodes) and A* ratio (mean over successful
    episodes) of one run on one test set and map kind (``None``: both), averaged over the
    set's draws (or one ``draw``)."""
    per_draw = defaultdict(list)
    for e in run.episodes:
        if e["test_set"] == test_set and (kind is None or e["kind"] == kind):
            if draw is None or e["draw"] == draw:
                per_draw[e["draw"]].append(e)
    if not per_draw:
        return {m: math.nan for m in METRICS}
    rows = []
    for eps in per_draw.values():
        rows.append({
            "success": 100.0 * sum(e["success"] for e in eps) / len(eps),
            "class_acc": 100.0 * _nanmean(e["class_accuracy"] for e in eps),
            "astar": _nanmean(e["astar_ratio"] for e in eps),
        })
    return {m: _nanmean(r[m] for r in rows) for m in METRICS}


def run_eta(run: RunResult) -> float:
    """η_est of a run: the mean over the four one-vs-all classifiers."""
    return _nanmean(_float(r["eta_est"]) for r in run.vc)


def _group(runs: Iterable[RunResult], protocol: str) -> dict[str, list[RunResult]]:
    out: dict[str, list[RunResult]] = defaultdict(list)
    for r in runs:
        if r.protocol == protocol:
            out[r.name].append(r)
    return out


def _order(groups: dict) -> list[str]:
    arch_rank = {a: i for i, a in enumerate(ARCHS + BEYOND_ARCHS)}
    return sorted(groups, key=lambda n: (arch_rank.get(n.split("-")[0], 9), n))


def _sweep_points(runs: Sequence[RunResult], protocol: str, base_arch: str) -> dict[float, list[RunResult]]:
    """λ -> runs; λ = 0 is the unregularised arch of the fast protocol (dnc for dnc_reg)."""
    points: dict[float, list[RunResult]] = defaultdict(list)
    for r in runs:
        if r.protocol == protocol:
            points[float(r.variant.get("l2_lambda", math.nan))].append(r)
    zero = "dnc" if base_arch == "dnc_reg" else base_arch
    for r in runs:
        if r.protocol == "fast" and r.name == zero and r.seed in {0, 1, 2}:
            points[0.0].append(r)
    return dict(sorted(points.items()))


def _extrap_cds(group: Iterable[RunResult]) -> list[float]:
    """Extrapolation cul-de-sac success (%) of each run of ``group``."""
    return [run_metrics(r, "extrap", "cul_de_sac")["success"] for r in group]
