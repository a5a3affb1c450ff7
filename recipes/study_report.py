"""The reproduction report: tables, figures and verdicts from the study's committed CSVs.

Reads ``results/<protocol>/<name>/seed<k>/`` (``run.json``, ``episodes.csv``, ``vc.csv``,
``pca.csv``, ``logs/scalars/val/success.csv``), writes aggregate CSVs beside them, figures
under ``results/figures/`` and the markdown report (``docs/reproduction.md``). Every number
in the report is computed here from those files; none is typed by hand.

Aggregation: a run's figure on a test set is the mean over the three draws of that set
(seeds 0, 1, 2 of the set generator); across training seeds we report the mean and
Student's t 95 % interval of the mean (:func:`memnav_rl.evaluation.seed_interval`), clipped to
the range the figure can take (0–100 % for rates, ≥ 0 otherwise).
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import study
import study_measures

from memnav_rl.evaluation import seed_interval, write_rows_csv
from memnav_rl.evaluation.paper_tables import ARCH_NAMES, KIND_NAMES, PAPER_RESULTS, PAPER_TABLE_II

KINDS = ("parallel_walls", "cul_de_sac")
ACTIONS = ("down", "right", "up", "left")
METRICS = ("success", "class_acc", "astar")
LENGTH_BINS = ((20, 30), (30, 40), (40, 50), (50, 60), (60, 70), (70, 80), (80, 90),
               (90, 100), (100, 110), (110, 121))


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


def load_runs(out: Path, protocols: Iterable[str] = study.PROTOCOLS) -> list[RunResult]:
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
                    alias = study.run_by_key(f"{protocol}/{run_dir.parent.name}/{run_dir.name}")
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


def _group(runs: Iterable[RunResult], protocol: str) -> dict[str, list[RunResult]]:
    out: dict[str, list[RunResult]] = defaultdict(list)
    for r in runs:
        if r.protocol == protocol:
            out[r.name].append(r)
    return out


# ---------------------------------------------------------------- tables III, IV and II
def aggregate_rows(runs: Sequence[RunResult], protocol: str) -> list[dict]:
    """Per (arch, test set, map kind): mean and 95 % t interval over seeds, and the paper's."""
    rows = []
    for name, group in _group(runs, protocol).items():
        for test_set in study.TEST_SETS:
            for kind in KINDS:
                row = {"protocol": protocol, "name": name, "arch": group[0].arch, "test_set": test_set,
                       "kind": kind, "seeds": len(group)}
                for m in METRICS:
                    vals = [run_metrics(r, test_set, kind)[m] for r in group]
                    mean, lo, hi = seed_interval(vals, bounds=_bounds(m))
                    row.update({m: mean, f"{m}_lo": lo, f"{m}_hi": hi})
                paper = PAPER_RESULTS.get(test_set, {}).get(name, {}).get(kind)
                if paper:
                    row.update(paper_success=paper["success_pct"], paper_class_acc=paper["class_acc_pct"],
                               paper_astar=paper["astar_ratio"])
                rows.append(row)
    return rows


def _table_iii_iv(runs: Sequence[RunResult], protocol: str, test_set: str) -> str:
    groups = _group(runs, protocol)
    lines = [
        "| Model | Map Type | seeds | Success (%) | Class. Acc (%) | A* Ratio | paper: Success / Acc / Ratio |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in _order(groups):
        group = groups[name]
        for kind in KINDS:
            m = [run_metrics(r, test_set, kind) for r in group]
            paper = PAPER_RESULTS.get(test_set, {}).get(name, {}).get(kind)
            ptxt = (f"{paper['success_pct']:.1f} / {paper['class_acc_pct']:.1f} / {paper['astar_ratio']:.3f}"
                    if paper else "–")
            lines.append(
                f"| {ARCH_NAMES.get(name, name)} | {KIND_NAMES[kind]} | {len(group)} "
                f"| {_agg([x['success'] for x in m], metric='success')} "
                f"| {_agg([x['class_acc'] for x in m], metric='class_acc')} "
                f"| {_agg([x['astar'] for x in m], 3)} | {ptxt} |"
            )
    return "\n".join(lines)


def _order(groups: dict) -> list[str]:
    arch_rank = {a: i for i, a in enumerate(study.ARCHS + study.BEYOND_ARCHS)}
    return sorted(groups, key=lambda n: (arch_rank.get(n.split("-")[0], 9), n))


def _per_seed_table(runs: Sequence[RunResult], protocol: str) -> str:
    lines = [
        "| Model | seed | frames | interp PW / CdS success (%) | extrap PW / CdS success (%) "
        "| extrap CdS class. acc (%) | extrap CdS A* ratio | η_est (mean of 4) | radius |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    groups = _group(runs, protocol)
    for name in _order(groups):
        for r in sorted(groups[name], key=lambda r: r.seed):
            i = [run_metrics(r, "interp", k)["success"] for k in KINDS]
            x = [run_metrics(r, "extrap", k) for k in KINDS]
            radius = _float(r.vc[0]["radius"]) if r.vc else math.nan
            lines.append(
                f"| {ARCH_NAMES.get(name, name)} | {r.seed} | {int(r.status.get('frames', 0)):,} "
                f"| {i[0]:.1f} / {i[1]:.1f} | {x[0]['success']:.1f} / {x[1]['success']:.1f} "
                f"| {x[1]['class_acc']:.1f} | {x[1]['astar']:.3f} | {run_eta(r):.1f} | {radius:.2f} |"
            )
    return "\n".join(lines)


def vc_rows(runs: Sequence[RunResult], protocol: str) -> list[dict]:
    """Table II aggregated: per (arch, action) the mean and interval of each VC figure."""
    rows = []
    for name, group in _group(runs, protocol).items():
        radius = seed_interval([_float(r.vc[0]["radius"]) for r in group if r.vc], bounds=POSITIVE)
        for action in ACTIONS:
            row = {"protocol": protocol, "name": name, "class": action, "seeds": len(group),
                   "radius": radius[0], "radius_lo": radius[1], "radius_hi": radius[2]}
            for col in ("eta_est", "margin", "n_support", "train_error_pct"):
                vals = [_float(v[col]) for r in group for v in r.vc if v["class"] == action]
                mean, lo, hi = seed_interval(vals, bounds=_bounds(col))
                row.update({col: mean, f"{col}_lo": lo, f"{col}_hi": hi})
            paper = PAPER_TABLE_II.get(name)
            if paper:
                eta, margin, nsv, err = paper[1][action]
                row.update(paper_radius=paper[0], paper_eta_est=eta, paper_margin=margin,
                           paper_n_support=nsv, paper_train_error_pct=err)
            rows.append(row)
    return rows


_VC_COLUMNS = (("eta_est", "η_est", 1), ("margin", "margin", 2), ("n_support", "nSV", 0),
               ("train_error_pct", "Training Err. (%)", 1))


def _table_ii(runs: Sequence[RunResult], protocol: str) -> str:
    groups = _group(runs, protocol)
    lines = ["| Model (radius) | Measure | " + " | ".join(a.capitalize() for a in ACTIONS) + " |",
             "|---|---|---|---|---|---|"]
    for name in _order(groups):
        group = groups[name]
        radius = _agg([_float(r.vc[0]["radius"]) for r in group if r.vc], 2)
        paper = PAPER_TABLE_II.get(name)
        label = f"{ARCH_NAMES.get(name, name)} ({radius}; paper {paper[0]})" if paper else \
            f"{ARCH_NAMES.get(name, name)} ({radius})"
        for k, (col, title, digits) in enumerate(_VC_COLUMNS):
            cells = []
            for action in ACTIONS:
                vals = [_float(v[col]) for r in group for v in r.vc if v["class"] == action]
                text = _agg(vals, digits, metric=col)
                if paper:  # PAPER_TABLE_II: (eta, margin, nSV, training error %) per action
                    text += f" (paper {paper[1][action][k]})"
                cells.append(text)
            lines.append(f"| {label} | {title} | " + " | ".join(cells) + " |")
            label = ""
    return "\n".join(lines)


# ------------------------------------------------------------------------------- figures
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


COLOURS = {"ff": "tab:gray", "lstm": "tab:blue", "dnc": "tab:orange", "dnc_reg": "tab:green",
           "gru": "tab:purple", "transformer": "tab:brown", "lru": "tab:pink"}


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
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def fig4(runs: Sequence[RunResult], protocol: str, path: Path) -> Path | None:
    """The PCA of the last upstream layer (seed 0 of each arch), coloured by the expert's action."""
    chosen = [r for r in runs if r.protocol == protocol and r.pca]
    order = study.ARCHS + study.BEYOND_ARCHS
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
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
            ax.set_xlabel(f"λ ({study.PAPER_L2_NORM} normalisation; leftmost point: λ = 0)")
            ax.set_ylabel(f"extrap cul-de-sac {'success' if metric == 'success' else 'class. acc'} (%)")
            ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("L2 penalty on the memory/LSTM group against extrapolation (fast protocol; band: 95 % t over seeds)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def sweep_choice(runs: Sequence[RunResult], protocol: str, arch: str, reference: str | None = None,
                 min_interp: float = 95.0) -> dict:
    """The λ of a sweep with the highest mean extrapolation cul-de-sac success, among the λ
    whose every seed keeps interpolation (cul-de-sac success ≥ ``min_interp`` %), tested
    against λ = 0 and against the ``fast`` protocol's ``reference`` arch (Welch's t over
    seeds, two-sided).

    Returns ``{"complete", "best", "seeds", "by_lambda": {λ: (mean, lo, hi, n)},
    "eligible", "vs": {name: {"mean", "lo", "hi", "n", "diff", "p"}}}``; ``best`` is
    ``None`` while no λ > 0 has a finished seed. ``p_adjusted`` is Bonferroni's, ``p`` times
    the number of eligible λ: the best λ is picked from the same runs it is tested on.
    """
    points = _sweep_points(runs, protocol, arch)
    planned = {r.key for r in study.protocol_runs(protocol)}
    done = {f"{r.protocol}/{r.name}/seed{r.seed}" for r in runs if r.protocol == protocol}

    by_lambda = {lam: (*seed_interval(_extrap_cds(g), bounds=(0.0, 100.0)), len(g)) for lam, g in points.items()}
    eligible = [lam for lam, g in points.items() if lam > 0 and g
                and all(run_metrics(r, "interp", "cul_de_sac")["success"] >= min_interp for r in g)]
    out = {"complete": planned <= done, "by_lambda": by_lambda, "eligible": eligible, "best": None,
           "seeds": 0, "vs": {}}
    if not eligible:
        return out
    best = max(eligible, key=lambda lam: by_lambda[lam][0])
    best_vals = _extrap_cds(points[best])
    out.update(best=best, seeds=len(best_vals))
    others = {"λ = 0": _extrap_cds(points.get(0.0, []))}
    if reference is not None:
        others[f"fast {reference}"] = _extrap_cds([r for r in runs if r.protocol == "fast" and r.name == reference])
    for name, vals in others.items():
        if not vals:
            continue
        mean, lo, hi = seed_interval(vals, bounds=(0.0, 100.0))
        p = _welch(best_vals, vals)
        out["vs"][name] = {"mean": mean, "lo": lo, "hi": hi, "n": len(vals),
                           "diff": by_lambda[best][0] - mean, "p": p,
                           "p_adjusted": min(1.0, p * len(eligible)) if math.isfinite(p) else p}
    return out


# --------------------------------------------------------------------- the VC question
def rank_correlation(runs: Sequence[RunResult], protocol: str) -> dict:
    """Spearman and Kendall between η_est and extrapolation success over (arch, seed) runs."""
    from scipy.stats import kendalltau, spearmanr

    chosen = [r for r in runs if r.protocol == protocol and r.name in study.ARCHS and r.vc]
    eta = [run_eta(r) for r in chosen]
    succ = [run_metrics(r, "extrap", None)["success"] for r in chosen]
    out = {"n": len(chosen)}
    if len(chosen) >= 3 and len(set(succ)) > 1:
        rho, p_rho = spearmanr(eta, succ)
        tau, p_tau = kendalltau(eta, succ)
        out.update(spearman=float(rho), spearman_p=float(p_rho), kendall=float(tau), kendall_p=float(p_tau))
    by_arch = defaultdict(list)
    for r, e, s in zip(chosen, eta, succ):
        by_arch[r.arch].append((e, s))
    arch_eta = {a: _nanmean(e for e, _ in v) for a, v in by_arch.items()}
    arch_succ = {a: _nanmean(s for _, s in v) for a, v in by_arch.items()}
    out["vc_order"] = sorted(arch_eta, key=arch_eta.get)
    out["extrap_order"] = sorted(arch_succ, key=lambda a: -arch_succ[a])
    out["arch_eta"], out["arch_success"] = arch_eta, arch_succ
    return out


# ----------------------------------------------------------------------------- verdicts
def _extrap_cds(group: Iterable[RunResult]) -> list[float]:
    """Extrapolation cul-de-sac success (%) of each run of ``group``."""
    return [run_metrics(r, "extrap", "cul_de_sac")["success"] for r in group]


def _arch_stat(runs, protocol, arch, test_set, kind, metric):
    vals = [run_metrics(r, test_set, kind)[metric] for r in runs if r.protocol == protocol and r.name == arch]
    return seed_interval(vals, bounds=_bounds(metric)), len(vals)


def claims(runs: Sequence[RunResult], protocol: str) -> list[dict]:
    """The paper's claims, each judged on ``protocol``'s runs by a stated rule."""
    have = {r.name for r in runs if r.protocol == protocol}
    if not set(study.ARCHS) <= have:
        return []
    s = {a: _arch_stat(runs, protocol, a, "extrap", "cul_de_sac", "success")[0] for a in study.ARCHS}
    si = {a: _arch_stat(runs, protocol, a, "interp", None, "success")[0] for a in study.ARCHS}
    si_cds = {a: _arch_stat(runs, protocol, a, "interp", "cul_de_sac", "success")[0] for a in study.ARCHS}
    ratio = _arch_stat(runs, protocol, "dnc_reg", "extrap", None, "astar")[0]
    out = []

    mem = ("lstm", "dnc", "dnc_reg")
    ff_fails = si_cds["ff"][0] < 80 and all(si_cds["ff"][0] < si_cds[a][0] for a in mem)
    out.append({
        "claim": "FF fails on cul-de-sacs (interpolation cul-de-sac success far below the memory nets)",
        "rule": "FF's mean interp cul-de-sac success < 80 % and below every memory net's",
        "evidence": f"FF {si_cds['ff'][0]:.1f} %; memory nets " +
                    ", ".join(f"{a} {si_cds[a][0]:.1f} %" for a in mem),
        "verdict": "reproduced" if ff_fails else "not reproduced",
    })
    lows = [a for a in mem if si[a][0] < 99.0]
    near = [a for a in mem if si[a][0] >= 95.0]
    out.append({
        "claim": "The memory nets reach 100 % success on interpolation",
        "rule": "mean interp success (both map types) ≥ 99 % for LSTM, DNC and regularized DNC "
                "(partly: ≥ 95 % for some)",
        "evidence": ", ".join(f"{a} {_fmt(*si[a])} %" for a in mem),
        "verdict": "reproduced" if not lows else ("partly" if near else "not reproduced"),
    })
    best = max(study.ARCHS, key=lambda a: s[a][0])
    overlap = [a for a in study.ARCHS if a != "dnc_reg" and math.isfinite(s["dnc_reg"][1])
               and s[a][2] >= s["dnc_reg"][1]]
    ratio_ok = math.isfinite(ratio[0]) and abs(ratio[0] - 1.0) <= 0.05
    if best == "dnc_reg" and not overlap and ratio_ok:
        verdict = "reproduced"
    elif best == "dnc_reg" or (s["dnc_reg"][0] >= max(s[a][0] for a in study.ARCHS) - 5):
        verdict = "partly"
    else:
        verdict = "not reproduced"
    out.append({
        "claim": "The regularized DNC generalizes best on extrapolation, with an A* ratio ≈ 1",
        "rule": "dnc_reg has the highest mean extrap cul-de-sac success, no other arch's interval "
                "reaches its lower bound, and its extrap A* ratio is within 1 ± 0.05 (partly: highest, "
                "or within 5 points of the highest)",
        "evidence": "extrap cul-de-sac success " + ", ".join(f"{a} {s[a][0]:.1f} %" for a in study.ARCHS)
                    + f"; dnc_reg A* ratio {ratio[0]:.3f}",
        "verdict": verdict,
    })
    dnc_low = s["dnc"][0] < min(s["lstm"][0], s["dnc_reg"][0])
    out.append({
        "claim": "The DNC overfits: about 55 % extrapolation success, below the LSTM and the regularized DNC",
        "rule": "dnc's mean extrap cul-de-sac success below both lstm's and dnc_reg's, and within 40–70 % "
                "(partly: below both, outside that range)",
        "evidence": f"dnc {_fmt(*s['dnc'])} %; lstm {s['lstm'][0]:.1f} %; "
                    f"dnc_reg {s['dnc_reg'][0]:.1f} %",
        "verdict": ("reproduced" if dnc_low and 40 <= s["dnc"][0] <= 70 else
                    "partly" if dnc_low else "not reproduced"),
    })
    rc = rank_correlation(runs, protocol)
    paper_vc = ["dnc_reg", "lstm", "dnc", "ff"]
    vc_order = rc["vc_order"]
    out.append({
        "claim": "The VC ranking is regularized DNC < LSTM < DNC < FF",
        "rule": "the archs sorted by mean η_est (over seeds and the four actions) give exactly that "
                "order (partly: dnc_reg lowest or FF highest)",
        "evidence": " < ".join(f"{a} ({rc['arch_eta'][a]:.1f})" for a in vc_order),
        "verdict": ("reproduced" if vc_order == paper_vc else
                    "partly" if vc_order[0] == "dnc_reg" or vc_order[-1] == "ff" else "not reproduced"),
    })
    rho = rc.get("spearman", math.nan)
    p = rc.get("spearman_p", math.nan)
    predicts = rc["vc_order"] == rc["extrap_order"]
    out.append({
        "claim": "The VC ranking predicts the extrapolation ranking",
        "rule": "the arch order by η_est equals the order by extrap success, and over the runs η_est and "
                "extrap success are negatively rank-correlated with Spearman p < 0.05 (partly: one of the two)",
        "evidence": f"VC order {' < '.join(rc['vc_order'])}; extrap order (best first) "
                    f"{' > '.join(rc['extrap_order'])}; Spearman ρ = {rho:.2f} (p = {p:.3f}), "
                    f"Kendall τ = {rc.get('kendall', math.nan):.2f} (p = {rc.get('kendall_p', math.nan):.3f}), "
                    f"n = {rc['n']} runs",
        "verdict": ("reproduced" if predicts and rho < 0 and p < 0.05 else
                    "partly" if predicts or (rho < 0 and p < 0.05) else "not reproduced"),
    })
    return out


# Why a claim may not hold here, by claim (its first words) and protocol. Words only: every
# figure a reason leans on is in the tables of the report.
_REASONS = {
    "FF fails": "–",
    "The memory nets reach": "a budget of 300k frames (fast) or 1M (paper) against the paper's "
                             "unstated, larger one; the learning curves show whether a net had converged",
    "The regularized DNC generalizes": "the penalty: the fast protocol's λ = 1e-3 under Σθ² is a strong "
                                       "penalty per parameter, the paper's λ = 0.1 is of unstated "
                                       "normalisation; compare the reg_norm and reg_sweep tables",
    "The DNC overfits": "our DNC is trained without gradients through the memory across steps, as the "
                        "paper says, but on fewer frames and (fast) with Adam and a β schedule; the "
                        "paper's figure comes from one run on one test draw",
    "The VC ranking is": "η_est = R²·|w|² rests on 100 expert episodes and one-vs-all SVMs at C = 1; "
                         "its spread over seeds (Table II) is as large as the gaps between archs",
    "The VC ranking predicts": "with few seeds per arch and overlapping intervals on both axes, a rank "
                               "correlation over runs has little power",
}


# Where a protocol's own settings give the likelier reason (the paper protocol has the
# paper's optimiser, λ and β, so the fast protocol's deviations cannot explain it).
_PROTOCOL_REASONS = {
    ("paper", "The regularized DNC generalizes"):
        "not the optimiser or β (this protocol has the paper's); the penalty's normalisation is "
        "unstated: under the mean of θ² (kept here) λ = 0.1 is a light penalty per parameter, and "
        "with 3 seeds the intervals of the memory nets overlap; see the reg_norm and reg_sweep tables",
    ("paper", "The DNC overfits"):
        "with the paper's optimiser, β and 1M frames our DNC does not fall to 55 %; the paper's "
        "figure comes from one run on one test draw, ours from 3 seeds × 3 draws",
}


def _reason(claim: dict, protocol: str) -> str:
    if claim["verdict"] == "reproduced":
        return "–"
    for (name, head), text in _PROTOCOL_REASONS.items():
        if name == protocol and claim["claim"].startswith(head):
            return text
    for head, text in _REASONS.items():
        if claim["claim"].startswith(head):
            return text
    return "–"


# ------------------------------------------------------------------------------ report
def _status_lines(out: Path, runs: Sequence[RunResult]) -> list[str]:
    lines = ["| protocol | runs done | runs planned | not yet run |", "|---|---|---|---|"]
    done = {(r.protocol, r.name, r.seed) for r in runs}
    for protocol in study.PROTOCOLS:
        planned = study.protocol_runs(protocol)
        missing = [r for r in planned if (r.protocol, r.name, r.seed) not in done]
        names = ", ".join(f"{r.name}/s{r.seed}" for r in missing[:12]) + (" …" if len(missing) > 12 else "")
        lines.append(f"| {protocol} | {len(planned) - len(missing)} | {len(planned)} | {names or '–'} |")
    return lines


def _norm_table(runs: Sequence[RunResult]) -> str:
    lines = ["| normalisation at λ = 0.1 | seed | val. success (train maps, best) | interp CdS success (%) "
             "| extrap CdS success (%) | extrap CdS class. acc (%) | η_est |", "|---|---|---|---|---|---|---|"]
    for r in sorted((r for r in runs if r.protocol == "reg_norm"), key=lambda r: study.NORMS.index(r.variant.get("l2_norm", "sum"))):
        best = r.status.get("best_counters", {}).get("best_success", math.nan)
        best_txt = f"{100 * best:.1f} %" if math.isfinite(best) else "–"
        i = run_metrics(r, "interp", "cul_de_sac")
        x = run_metrics(r, "extrap", "cul_de_sac")
        lines.append(f"| {r.variant.get('l2_norm')} | {r.seed} | {best_txt} | {i['success']:.1f} "
                     f"| {x['success']:.1f} | {x['class_acc']:.1f} | {run_eta(r):.1f} |")
    return "\n".join(lines)


def _sweep_table(runs: Sequence[RunResult], protocol: str, arch: str) -> str:
    points = _sweep_points(runs, protocol, arch)
    lines = ["| λ | seeds | interp CdS success (%) | extrap CdS success (%) | extrap CdS class. acc (%) | η_est |",
             "|---|---|---|---|---|---|"]
    for lam, group in points.items():
        lines.append(
            f"| {lam:g} | {len(group)} | {_agg([run_metrics(r, 'interp', 'cul_de_sac')['success'] for r in group], metric='success')} "
            f"| {_agg([run_metrics(r, 'extrap', 'cul_de_sac')['success'] for r in group], metric='success')} "
            f"| {_agg([run_metrics(r, 'extrap', 'cul_de_sac')['class_acc'] for r in group], metric='class_acc')} "
            f"| {_agg([run_eta(r) for r in group])} |"
        )
    return "\n".join(lines)


def _draws_table(runs: Sequence[RunResult], protocol: str) -> str:
    groups = _group(runs, protocol)
    lines = ["| Model | test set | " + " | ".join(f"draw {d}: success (%)" for d in study.TEST_DRAWS)
             + " | spread (max − min) |", "|---|---|" + "---|" * (len(study.TEST_DRAWS) + 1)]
    for name in _order(groups):
        for test_set in study.TEST_SETS:
            means = [seed_interval([run_metrics(r, test_set, None, d)["success"] for r in groups[name]])[0]
                     for d in study.TEST_DRAWS]
            finite = [m for m in means if math.isfinite(m)]
            spread = max(finite) - min(finite) if finite else math.nan
            lines.append(f"| {ARCH_NAMES.get(name, name)} | {test_set} | "
                         + " | ".join(f"{m:.1f}" for m in means) + f" | {spread:.1f} |")
    return "\n".join(lines)


def _wall_table(runs: Sequence[RunResult]) -> str:
    lines = ["| run | frames | train (s) | frames/s | eval + VC (s) | code |", "|---|---|---|---|---|---|"]
    for r in runs:
        st = r.status
        frames = int(st.get("frames", 0))
        train = float(st.get("train_wall_s", math.nan))
        ev = float(st.get("eval_wall_s", 0.0)) + float(st.get("vc_wall_s", 0.0))
        lines.append(f"| {r.protocol}/{r.name}/s{r.seed} | {frames:,} | {train:.0f} | "
                     f"{frames / train if train > 0 else math.nan:.0f} | {ev:.0f} | {st.get('code', '?')} |")
    return "\n".join(lines)


def _rel(path: Path | None, doc: Path) -> str | None:
    return None if path is None else os.path.relpath(path, doc.parent)


def write_aggregates(out: Path, runs: Sequence[RunResult]) -> list[Path]:
    written = []
    for protocol in ("fast", "paper"):
        if any(r.protocol == protocol for r in runs):
            written.append(write_rows_csv(aggregate_rows(runs, protocol), out / protocol / "tables_III_IV.csv"))
            written.append(write_rows_csv(vc_rows(runs, protocol), out / protocol / "table_II.csv"))
    return written


def write_report(out: Path, doc: Path, readme: Path | None = None) -> Path:
    """Aggregate CSVs, figures and ``doc`` (markdown) from the runs under ``out``; with
    ``readme``, also its headline table (between the markers)."""
    out, doc = Path(out), Path(doc)
    runs = load_runs(out)
    write_aggregates(out, runs)
    figs = out / "figures"
    hardware = next((r.status.get("hardware") for r in runs if r.status.get("hardware")), {})
    md = [
        "# Reproduction of Chen et al. (2017): which findings hold",
        "",
        "Generated by `python recipes/reproduce_paper.py report` from the CSVs under `results/`; "
        "no number below is typed by hand. Runs: `python recipes/reproduce_paper.py run --protocols ...` "
        "(resumable; see `recipes/study.py` for every protocol's overrides).",
        "",
        "**How to read the numbers.** A run's figure on a test set is the mean over three draws of that set "
        f"(generator seeds {', '.join(map(str, study.TEST_DRAWS))}: 100 interpolation maps, 202 extrapolation maps "
        "each). Across training seeds: the mean and, in brackets, Student's t 95 % interval of the mean, clipped to the range the figure can take (0–100 % for rates) "
        "(no interval with one seed). The paper's numbers come from one training run on one draw. "
        "Checkpoint selection (`best.pt`) uses greedy validation on every second *training* map only; "
        "no test map is seen before the final evaluation.",
        "",
        f"Hardware: {hardware.get('cpus', '?')} CPU cores ({hardware.get('processor', '?')}), "
        f"torch {hardware.get('torch', '?')}, no GPU.",
        "",
        "## Status of the study",
        "",
        *_status_lines(out, runs),
        "",
    ]
    for protocol, title in (("fast", "`fast`: the front door's small default (Adam 1e-3, clipping, β schedule, "
                                     "300k frames; dnc_reg at the front door's λ, which each run's `run.json` "
                                     "names: λ = 1e-3 under Σθ² in the runs made before runs kept their policy)"),
                            ("paper", "`paper`: RMSProp 1e-4, β = 0 from the first frame, no clipping, 1M frames, "
                                      f"λ = 0.1 under the `{study.PAPER_L2_NORM}` normalisation")):
        if not any(r.protocol == protocol for r in runs):
            md += [f"## Protocol {title}", "", "No finished run yet.", ""]
            continue
        md += [f"## Protocol {title}", "",
               "### Table III (interpolation, 200-step limit)", "", _table_iii_iv(runs, protocol, "interp"), "",
               "### Table IV (extrapolation, 500-step limit)", "", _table_iii_iv(runs, protocol, "extrap"), "",
               "### Per seed", "", _per_seed_table(runs, protocol), "",
               "### Table II (VC-dimension estimates, 100 expert episodes on the training maps, C = 1)", "",
               _table_ii(runs, protocol), ""]
        rc = rank_correlation(runs, protocol)
        if "spearman" in rc:
            md += [f"**η_est against extrapolation success** (all map types, over the {rc['n']} (arch, seed) runs): "
                   f"Spearman ρ = {rc['spearman']:.2f} (p = {rc['spearman_p']:.3f}), "
                   f"Kendall τ = {rc['kendall']:.2f} (p = {rc['kendall_p']:.3f}). "
                   f"VC order (lowest η first): {' < '.join(rc['vc_order'])}; extrapolation order (best first): "
                   f"{' > '.join(rc['extrap_order'])}.", ""]
        md += ["### Robustness to the test-set draw (mean success over seeds, both map types)", "",
               _draws_table(runs, protocol), ""]
        for fig_path, caption in (
            (fig5(runs, protocol, figs / f"fig5_{protocol}.png"), "Fig. 5: class. accuracy and A* ratio against obstacle length"),
            (fig4(runs, protocol, figs / f"fig4_{protocol}.png"), "Fig. 4: PCA of the last upstream layer (seed 0)"),
            (learning_curves(runs, protocol, figs / f"curves_{protocol}.png"), "Learning curves (validation on training maps)"),
        ):
            if fig_path is not None:
                md += [f"![{caption}]({_rel(fig_path, doc)})", ""]
        verdicts = claims(runs, protocol)
        if verdicts:
            md += ["### The paper's claims on this protocol", "",
                   "| claim | verdict | evidence | rule | most likely reason where it does not hold |",
                   "|---|---|---|---|---|"]
            md += [f"| {c['claim']} | **{c['verdict']}** | {c['evidence']} | {c['rule']} "
                   f"| {_reason(c, protocol)} |" for c in verdicts]
            md += [""]
    if any(r.protocol == "beyond" for r in runs):
        md += ["## Beyond the paper: GRU, windowed transformer, LRU (`beyond`, the fast protocol's settings)", "",
               "These memories are not in the paper; they are reported here apart from its tables.", "",
               "### Interpolation", "", _table_iii_iv(runs, "beyond", "interp"), "",
               "### Extrapolation", "", _table_iii_iv(runs, "beyond", "extrap"), "",
               "### Per seed", "", _per_seed_table(runs, "beyond"), "",
               "### VC estimates", "", _table_ii(runs, "beyond"), ""]
        path = fig5(runs, "beyond", figs / "fig5_beyond.png")
        if path is not None:
            md += [f"![Fig. 5 layout, beyond the paper]({_rel(path, doc)})", ""]
    md += ["## The regularization question", "",
           "The paper puts an L2 penalty with λ = 0.1 on the parameters that use or update the memory and the "
           "LSTM, without saying how it is normalised. Four readings at λ = 0.1, one seed each, on the `fast` "
           "protocol (`reg_norm`):", "", _norm_table(runs), "",
           f"Kept for the paper protocol and the sweeps: `{study.PAPER_L2_NORM}` (see the choice below).", "",
           "### λ sweep, regularized DNC (`reg_sweep`; λ = 0 is the plain DNC of the `fast` protocol)", "",
           _sweep_table(runs, "reg_sweep", "dnc_reg"), "",
           "### λ sweep, the same penalty on the LSTM layer (`lstm_reg`; λ = 0 is the `fast` LSTM)", "",
           _sweep_table(runs, "lstm_reg", "lstm"), ""]
    sweep = sweep_figure(runs, figs / "l2_sweep.png")
    if sweep is not None:
        md += [f"![λ sweep]({_rel(sweep, doc)})", ""]
    md += [*_choice_lines(runs), *study_measures.section(runs, out, doc, _rel),
           "## Wall time per run", "", _wall_table(runs), ""]
    doc.parent.mkdir(parents=True, exist_ok=True)
    doc.write_text("\n".join(md))
    if readme is not None and readme.is_file():
        update_readme(readme, headline(runs, os.path.relpath(doc, readme.parent)))
    return doc


def _choice_lines(runs: Sequence[RunResult]) -> list[str]:
    """Why the paper protocol and the sweeps use ``study.PAPER_L2_NORM``, from the reg_norm runs."""
    lines = ["### The choice of normalisation and of dnc_reg's default", ""]
    norm_runs = {r.variant.get("l2_norm"): r for r in runs if r.protocol == "reg_norm"}
    if not norm_runs:
        return [*lines, "No reg_norm run has finished yet.", ""]
    learned, stalled = [], []
    for norm in study.NORMS:
        r = norm_runs.get(norm)
        if r is None:
            continue
        interp = run_metrics(r, "interp", "cul_de_sac")["success"]
        (learned if interp >= 95.0 else stalled).append(f"`{norm}` ({interp:.1f} % interp cul-de-sac success)")
    missing = [f"`{n}`" for n in study.NORMS if n not in norm_runs]
    lines.append(
        "The paper's regularized DNC reached 100 % on interpolation, so its λ = 0.1 must be a penalty "
        "under which the net still learns. At λ = 0.1, one seed each: "
        + (f"learned: {', '.join(learned)}; " if learned else "")
        + (f"did not learn the task: {', '.join(stalled)}" if stalled else "every reading learned")
        + (f"; not yet run: {', '.join(missing)}" if missing else "") + "."
    )
    from memnav_rl.modules import make_policy

    group = sum(p.numel() for p in make_policy("dnc_reg").regularized_parameters())
    lines += ["", f"The study keeps `{study.PAPER_L2_NORM}` (λ·mean θ² over the group) for the paper protocol "
              "and the sweeps: it is the reading under which the paper's λ = 0.1 trains, and RMSProp (the "
              "paper's optimizer) has no decoupled form in torch. Under it λ = 0.1 is a light penalty, so the "
              f"sweep runs from {min(study.L2_SWEEP):g} up to {max(study.L2_SWEEP):g} (the group holds "
              f"{group:,} parameters, so the fast protocol's λ = 1e-3 under Σθ² is λ ≈ {1e-3 * group:.0f} "
              "under the mean).", ""]
    lines += _sweep_verdict(runs, "reg_sweep", "dnc_reg", "dnc_reg")
    lines += _confirm_lines(runs)
    lines += _sweep_verdict(runs, "lstm_reg", "lstm", None)
    return lines


def _welch(a: Sequence[float], b: Sequence[float]) -> float:
    from scipy.stats import ttest_ind

    if len(a) < 2 or len(b) < 2 or (np.std(a) == 0 and np.std(b) == 0):
        return math.nan
    return float(ttest_ind(a, b, equal_var=False).pvalue)


def _confirm_lines(runs: Sequence[RunResult]) -> list[str]:
    """dnc_reg at the front door's default on the fresh seeds of the ``confirm`` protocol,
    against the fast protocol's archs (the sweep's own figure is optimistic: it picked λ)."""
    confirm = [r for r in runs if r.protocol == "confirm"]
    planned = len(study.protocol_runs("confirm"))
    lam, norm = study.default_l2()
    head = (f"**Confirmation on fresh seeds** (`confirm`: dnc_reg at the default, λ = {lam:g} under `{norm}`, "
            f"seeds {', '.join(map(str, study.CONFIRM_SEEDS))}; the sweep picked λ by the extrapolation success of "
            "seeds 0–2, so its own figure is optimistic):")
    if not confirm:
        return [head + " no run has finished yet.", ""]

    mine = _extrap_cds(confirm)
    interp = [run_metrics(r, "interp", "cul_de_sac")["success"] for r in confirm]
    lines = [head + f" {len(confirm)} of {planned} runs finished. Interp cul-de-sac success "
             f"{_agg(interp, metric='success')} %, extrap cul-de-sac success {_agg(mine, metric='success')} %.", "",
             "| against (fast protocol) | seeds | extrap CdS success (%) | difference (points) | Welch's t p |",
             "|---|---|---|---|---|"]
    groups = _group(runs, "fast")
    above, beaten, level = [], [], []
    for name in _order(groups):
        if name not in study.ARCHS:
            continue
        theirs = _extrap_cds(groups[name])
        p = _welch(mine, theirs)
        diff = float(np.mean(mine) - np.mean(theirs))
        label = ARCH_NAMES[name] + (" (the earlier default)" if name == "dnc_reg" else "")
        lines.append(f"| {label} | {len(theirs)} | {_agg(theirs, metric='success')} "
                     f"| {diff:+.1f} | {'–' if not math.isfinite(p) else f'{p:.3f}'} |")
        (above if diff > 0 else beaten).append(label)
        if diff > 0 and not (math.isfinite(p) and p < 0.05):
            level.append(label)
    verdict = ("On fresh seeds the default has a higher mean than " + (", ".join(above) or "none of the fast archs")
               + (f"; below: {', '.join(beaten)}" if beaten else "") + ". "
               + (f"The difference is within the seed spread (p ≥ 0.05) against {', '.join(level)}."
                  if level else "Every difference above is significant at the 5 % level."))
    return [*lines, "", verdict, ""]


def _p(v: dict) -> str:
    if not math.isfinite(v["p"]):
        return "p not defined (no spread)"
    return f"Welch's t p = {v['p']:.3f}, {v['p_adjusted']:.3f} after Bonferroni for picking the best λ"


def _sweep_verdict(runs: Sequence[RunResult], protocol: str, arch: str, reference: str | None) -> list[str]:
    """The sweep's choice in words: the best λ, how far it is from λ = 0 (and from the fast
    protocol's ``reference``), whether the front door's default follows it (dnc_reg)."""
    c = sweep_choice(runs, protocol, arch, reference)
    name = ARCH_NAMES.get(arch, arch)
    if c["best"] is None:
        return [f"**{name}** (`{protocol}`): no λ has a finished seed yet.", ""]
    mean, lo, hi, n = c["by_lambda"][c["best"]]
    text = (f"**{name}** (`{protocol}`{'' if c['complete'] else ', not complete yet'}): of the λ that keep "
            "interpolation on every seed (interp cul-de-sac success ≥ 95 %), "
            f"λ = {c['best']:g} has the highest mean extrapolation cul-de-sac success, "
            f"{_fmt(mean, lo, hi, n=n)} over {n} seeds.")
    significant = []
    for other, v in c["vs"].items():
        text += (f" Against {other} ({_fmt(v['mean'], v['lo'], v['hi'], n=v['n'])}, {v['n']} seeds): "
                 f"{v['diff']:+.1f} points, {_p(v)}.")
        if math.isfinite(v["p"]) and v["p_adjusted"] < 0.05 and v["diff"] > 0:
            significant.append(other)
    text += (f" The gain over {' and '.join(significant)} is significant at the 5 % level after the "
             "correction; any other is not." if significant else
             " No gain is significant at the 5 % level with these seeds: the seed spread is larger than the "
             "differences between λ.")
    lines = [text, ""]
    if arch == "dnc_reg":
        lam, norm = study.default_l2()
        follows = norm == study.PAPER_L2_NORM and math.isclose(lam, c["best"])
        lines += [
            f"dnc_reg's default (`recipes/config/dagger_dnc.yaml`): `loss.l2_lambda={lam:g}`, `loss.l2_norm={norm}`"
            + (" — the sweep's best λ under the normalisation the study keeps: the best estimate the seeds give, "
               "an interpolation kept on every seed, and one normalisation for the front door and the paper "
               "protocol. The `fast` protocol's dnc_reg runs keep the earlier default (λ = 1e-3 under Σθ², "
               "pinned in `recipes/study.py`), so their committed results stay what they were."
               if follows else f" — not the sweep's best (λ = {c['best']:g} under `{study.PAPER_L2_NORM}`)."), ""]
    return lines


HEADLINE_START = "<!-- reproduction headline: generated by recipes/reproduce_paper.py report -->"
HEADLINE_END = "<!-- end of reproduction headline -->"


def headline(runs: Sequence[RunResult], doc_link: str) -> str:
    """The README's table: per protocol and arch, the figures the paper's headline rests on."""
    lines = [
        "| protocol | model | seeds | interp success (%) | extrap cul-de-sac success (%) "
        "| extrap cul-de-sac class. acc (%) | η_est | paper: extrap CdS success / acc |",
        "|---|---|---|---|---|---|---|---|",
    ]
    rows = []
    for protocol in ("fast", "paper"):
        groups = _group(runs, protocol)
        for name in _order(groups):
            if name in study.ARCHS:
                label = ARCH_NAMES[name]
                if protocol == "fast" and name == "dnc_reg":  # pinned: the default before the sweep
                    pinned = dict(o.split("=", 1) for o in study.FAST_DNC_REG_L2)
                    label += (f", λ = {float(pinned['loss.l2_lambda']):g} under "
                              f"`{pinned['loss.l2_norm']}` (the earlier default)")
                rows.append((protocol, name, label, groups[name]))
        choice = sweep_choice(runs, "reg_sweep", "dnc_reg") if protocol == "fast" else {"best": None}
        if choice["best"] is not None:  # the sweep's choice: the front door's dnc_reg default
            best = [r for r in runs if r.protocol == "reg_sweep" and r.variant.get("l2_lambda") == choice["best"]]
            rows.append(("fast", "dnc_reg", f"{ARCH_NAMES['dnc_reg']}, λ = {choice['best']:g} under `{study.PAPER_L2_NORM}` "
                         "(reg_sweep's choice, its seeds)", best))
            confirm = [r for r in runs if r.protocol == "confirm"]
            if confirm:
                lam, norm = study.default_l2()
                rows.append(("confirm", "dnc_reg", f"{ARCH_NAMES['dnc_reg']}, the default λ = {lam:g} under `{norm}` "
                             "(fresh seeds)", confirm))
    for protocol, name, label, g in rows:
        paper = PAPER_RESULTS["extrap"][name]["cul_de_sac"]
        lines.append(
            f"| {protocol} | {label} | {len(g)} "
            f"| {_agg([run_metrics(r, 'interp', None)['success'] for r in g], metric='success')} "
            f"| {_agg([run_metrics(r, 'extrap', 'cul_de_sac')['success'] for r in g], metric='success')} "
            f"| {_agg([run_metrics(r, 'extrap', 'cul_de_sac')['class_acc'] for r in g], metric='class_acc')} "
            f"| {_agg([run_eta(r) for r in g])} "
            f"| {paper['success_pct']:.1f} / {paper['class_acc_pct']:.1f} |"
        )
    note = (f"Mean over training seeds [Student's t 95 % interval, clipped to 0–100 %]; each seed's figure is the mean over "
            f"three draws of the test set. Full tables, figures and the verdict on each of the paper's "
            f"claims: [{doc_link}]({doc_link}).")
    return "\n".join([HEADLINE_START, "", *lines, "", note, "", HEADLINE_END])


def update_readme(readme: Path, block: str) -> bool:
    """Replace the generated block of ``readme`` (between the markers); False if absent."""
    text = readme.read_text()
    if HEADLINE_START not in text or HEADLINE_END not in text:
        return False
    head, rest = text.split(HEADLINE_START, 1)
    _, tail = rest.split(HEADLINE_END, 1)
    readme.write_text(head + block + tail)
    return True


def write_zoo(out: Path, protocols: Sequence[str] = ("fast", "paper")) -> list[Path]:
    """One weights-only checkpoint per (protocol, arch): the lowest finished seed's best.pt."""
    from memnav_rl.trainers.checkpoint import load_policy, save_checkpoint

    written = []
    for r in load_runs(out, protocols):
        if r.name not in study.ARCHS or r.path is None:
            continue
        target = Path(out) / "zoo" / f"{r.protocol}_{r.name}.pt"
        best = r.path / "checkpoints" / "best.pt"
        if target.exists() or not best.is_file():
            continue
        policy, _ = load_policy(best)
        save_checkpoint(target, policy, None, {"model": dict(policy.config), "study": r.status.get("overrides")},
                        {"frames": int(r.status.get("frames", 0)), "seed": r.seed})
        written.append(target)
    return written
