"""The report's figures (PNG, under ``results/figures/``): the paper's Fig. 4 and Fig. 5 per
protocol, the learning curves and the λ sweep; bands are the seeds' 95 % t interval.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from memnav_rl.evaluation import seed_interval
from memnav_rl.evaluation.paper_tables import ARCH_NAMES, KIND_NAMES

from ._format import _bounds
from .protocols import ARCHS, BEYOND_ARCHS, PAPER_L2_NORM
from .runs import (
    ACTIONS,
    KINDS,
    RunResult,
    _float,
    _group,
    _nanmean,
    _order,
    _sweep_points,
    run_metrics,
)

# Fig. 5's 10 m bins of obstacle length. The episodes are binned here rather than read from
# ``EvalResult.by_length``: that gives one row per exact length (the extrapolation set has 101
# lengths, about one map of each kind per length and draw), and its rows do not carry the
# counts a bin's mean needs (episodes with a finite accuracy, successful episodes for the
# A* ratio), so pooling them into bins would not give the committed figures' numbers.
LENGTH_BINS = ((20, 30), (30, 40), (40, 50), (50, 60), (60, 70), (70, 80), (80, 90),
               (90, 100), (100, 110), (110, 121))
COLOURS = {"ff": "tab:gray", "lstm": "tab:blue", "dnc": "tab:orange", "dnc_reg": "tab:green",
           "gru": "tab:purple", "transformer": "tab:brown", "lru": "tab:pink"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    """Lay ``fig`` out, write it to ``path`` (PNG, 110 dpi, folders made) and close it."""
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return path


def fig5(runs: Sequence[RunResult], protocol: str, path: Path) -> Path | None:
    """Class. accuracy and A* ratio against obstacle length on the extrapolation set: one
    panel per map type and metric, length bins of 10 m, one line per arch, band = the seeds'
    95 % t interval."""
    groups = _group(runs, protocol)
    if not groups:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    centres = [(lo + hi - 1) / 2 for lo, hi in LENGTH_BINS]
    for col, kind in enumerate(KINDS):
        for row, (metric, title) in enumerate((("class_accuracy", "class. accuracy (%)"),
                                                ("astar_ratio", "A* ratio"))):
            ax = axes[row][col]
            for name in _order(groups):
                per_seed = []
                for r in groups[name]:
                    vals = []
                    for lo, hi in LENGTH_BINS:
                        eps = [e[metric] for e in r.episodes if e["test_set"] == "extrap"
                               and e["kind"] == kind and lo <= e["length"] < hi]
                        v = _nanmean(eps)
                        vals.append(100 * v if metric == "class_accuracy" else v)
                    per_seed.append(vals)
                stats = [seed_interval([s[b] for s in per_seed], bounds=_bounds(metric))
                         for b in range(len(LENGTH_BINS))]
                mean = np.array([s[0] for s in stats])
                lo = np.array([s[1] for s in stats])
                hi = np.array([s[2] for s in stats])
                colour = COLOURS.get(groups[name][0].arch)
                ax.plot(centres, mean, marker="o", ms=3, color=colour,
                        label=f"{ARCH_NAMES.get(name, name)} (n={len(per_seed)})")
                ok = np.isfinite(lo)
                if ok.any():
                    ax.fill_between(np.array(centres)[ok], lo[ok], hi[ok], color=colour, alpha=0.2)
            if metric == "astar_ratio":
                ax.axhline(1.0, color="k", lw=0.6, ls=":")
            ax.set_title(f"{KIND_NAMES[kind]}: {title}")
            ax.set_xlabel("obstacle length (m), 10 m bins")
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"Fig. 5, {protocol} protocol: extrapolation set (mean over seeds, band: 95 % t interval)")
    return _save(fig, path)


def fig4(runs: Sequence[RunResult], protocol: str, path: Path) -> Path | None:
    """The PCA of the last upstream layer (seed 0 of each arch), coloured by the expert's action."""
    chosen = [r for r in runs if r.protocol == protocol and r.pca]
    order = ARCHS + BEYOND_ARCHS
    chosen = sorted({r.name: r for r in chosen}.values(), key=lambda r: order.index(r.arch))
    if not chosen:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(chosen), figsize=(4 * len(chosen), 4), squeeze=False)
    colours = ("tab:blue", "tab:orange", "tab:green", "tab:red")
    for ax, r in zip(axes[0], chosen):
        x = np.array([_float(p["pc1"]) for p in r.pca])
        y = np.array([_float(p["pc2"]) for p in r.pca])
        a = np.array([int(p["action"]) for p in r.pca])
        for k, action in enumerate(ACTIONS):
            ax.scatter(x[a == k], y[a == k], s=3, alpha=0.6, c=colours[k], label=action)
        radius = _float(r.vc[0]["radius"]) if r.vc else math.nan
        ax.set_title(f"{ARCH_NAMES.get(r.name, r.name)} (seed {r.seed}, R = {radius:.2f})", fontsize=9)
        ax.set_xlabel("PC 1")
        ax.set_ylabel("PC 2")
    axes[0][0].legend(markerscale=3, fontsize=8)
    fig.suptitle(f"Fig. 4, {protocol} protocol: last upstream layer on 100 expert episodes (train maps)")
    return _save(fig, path)


def learning_curves(runs: Sequence[RunResult], protocol: str, path: Path) -> Path | None:
    """Validation success (train maps, greedy) against frames, one line per seed."""
    groups = _group(runs, protocol)
    groups = {n: g for n, g in groups.items() if any(r.curve for r in g)}
    if not groups:
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name in _order(groups):
        colour = COLOURS.get(groups[name][0].arch)
        for i, r in enumerate(groups[name]):
            xs, ys = zip(*r.curve)
            ax.plot(xs, [100 * y for y in ys], color=colour, alpha=0.6, lw=1,
                    label=ARCH_NAMES.get(name, name) if i == 0 else None)
    ax.set_xlabel("training frames")
    ax.set_ylabel("validation success (%), train maps")
    ax.set_title(f"Learning curves, {protocol} protocol (one line per seed)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def sweep_figure(runs: Sequence[RunResult], path: Path) -> Path | None:
    """Extrapolation cul-de-sac success and class. accuracy against λ, seed bands."""
    series = {"dnc_reg": _sweep_points(runs, "reg_sweep", "dnc_reg"),
              "lstm": _sweep_points(runs, "lstm_reg", "lstm")}
    if not any(len(p) > 1 for p in series.values()):
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for arch, points in series.items():
        if len(points) < 2:
            continue
        lams = [lam for lam in points if lam > 0]
        floor = min(lams) / 10 if lams else 1e-6
        xs = [lam if lam > 0 else floor for lam in points]
        for ax, metric in zip(axes, ("success", "class_acc")):
            stats = [seed_interval([run_metrics(r, "extrap", "cul_de_sac")[metric] for r in g],
                                   bounds=_bounds(metric))
                     for g in points.values()]
            mean = np.array([s[0] for s in stats])
            lo = np.array([s[1] for s in stats])
            hi = np.array([s[2] for s in stats])
            ax.plot(xs, mean, marker="o", color=COLOURS[arch], label=ARCH_NAMES[arch])
            ok = np.isfinite(lo)
            ax.fill_between(np.array(xs)[ok], lo[ok], hi[ok], color=COLOURS[arch], alpha=0.2)
            ax.set_xscale("log")
            ax.set_xlabel(f"λ ({PAPER_L2_NORM} normalisation; leftmost point: λ = 0)")
            ax.set_ylabel(f"extrap cul-de-sac {'success' if metric == 'success' else 'class. acc'} (%)")
            ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("L2 penalty on the memory/LSTM group against extrapolation (fast protocol; band: 95 % t over seeds)")
    return _save(fig, path)
