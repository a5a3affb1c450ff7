"""The study's generalization measures: what η_est measures, and which measure predicts
extrapolation (tables, figures and the verdict of ``docs/reproduction.md``).

Every run's ``measures.csv`` is written from its committed ``policy.pt`` by
``python recipes/reproduce_paper.py measure``; this module only reads them, with the runs'
episodes, and pools the runs: each trained policy once (an alias, a protocol's view of
another protocol's run, is the same policy and is counted once).
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from memnav_rl.evaluation.confidence import rank_correlation_interval, wilson_interval

from .figures import COLOURS, _pyplot, _save
from .runs import run_metrics

# (key in measures.csv, label, log scale on the plots, the direction the measure's own
# reading predicts: -1 "lower is better", +1 "higher is better")
MEASURES = (
    ("eta_est", "η_est (paper: C = 1 on Ψ)", True, -1),
    ("eta_est_radius", "η_est, unit radius", True, -1),
    ("eta_est_per_unit", "η_est, units standardized", True, -1),
    ("eta_hard", "η, hard margin", True, -1),
    ("radius", "radius R", True, -1),
    ("margin", "SVM margin Δ", True, +1),
    ("normalized_margin_q50", "normalized logit margin, median", False, +1),
    ("normalized_margin_q05", "normalized logit margin, 5 %", False, +1),
    ("logit_margin_q50", "logit margin, median", False, +1),
    ("sharpness", "sharpness (CE rise, σ = 0.05)", False, -1),
    ("log10_spectral_over_margin", "log10 spectral product / margin", False, -1),
    ("weight_norm", "weight norm", True, -1),
    ("train_error_pct", "SVM training error %", False, -1),
    ("train_cds_success", "greedy success, training cul-de-sacs %", False, +1),
    ("train_success", "greedy success, training maps %", False, +1),
)
TARGET = "extrap cul-de-sac success (%)"
SOLVED = 95.0  # a seed "solves" the long cul-de-sacs at this extrapolation success (%)
BOOT_SEED = 0


def read_measures(run_dir: Path | None) -> dict[str, float]:
    """``{measure: value}`` of a run's ``measures.csv`` (``{}`` if it has none yet)."""
    if run_dir is None or not (Path(run_dir) / "measures.csv").is_file():
        return {}
    with open(Path(run_dir) / "measures.csv", newline="") as fh:
        return {row["measure"]: float(row["value"]) for row in csv.DictReader(fh)}


def pooled(runs: Sequence) -> list:
    """The runs with measures, each trained policy once (by its folder, links resolved)."""
    seen, out = set(), []
    for r in runs:
        if r.path is None or not read_measures(r.path):
            continue
        key = Path(r.path).resolve()
        if key not in seen:
            seen.add(key)
            out.append(r)
    return out


def _success(run, test_set: str) -> float:
    return run_metrics(run, test_set, "cul_de_sac")["success"]


def groups(runs: Sequence) -> list[tuple[str, list]]:
    """(label, runs): all pooled, each architecture, and the runs that interpolate
    (interp cul-de-sac success >= 95 %), where the test sets can no longer tell them apart."""
    out = [("all runs", list(runs))]
    by_arch = defaultdict(list)
    for r in runs:
        by_arch[r.arch].append(r)
    out += [(f"arch = {a}", v) for a, v in sorted(by_arch.items())]
    out.append(("interp CdS ≥ 95 %", [r for r in runs if _success(r, "interp") >= SOLVED]))
    return out


WITHIN = "within each arch"  # the group whose coefficient is computed inside each architecture


def correlation_rows(runs: Sequence, n_resamples: int = 2000) -> list[dict]:
    """One row per (measure, group): n, Spearman ρ and Kendall τ_b against extrapolation
    cul-de-sac success with their bootstrap 95 % intervals (resampling runs, seeded).

    The last group, :data:`WITHIN`, pools every run but ranks only against runs of the same
    architecture: the run-weighted mean of the within-architecture coefficients, resampled
    within each architecture. Where the pooled coefficient excludes 0 and this one does not,
    the pooled association is a difference between architectures, not a ranking of policies."""
    members = pooled(runs)
    rows = []
    for group, subset, strata in [*((g, m, None) for g, m in groups(members)),
                                  (WITHIN, members, [r.arch for r in members])]:
        target = [_success(r, "extrap") for r in subset]
        table = [read_measures(r.path) for r in subset]
        for key, label, _, sign in MEASURES:
            x = [m.get(key, math.nan) for m in table]
            row = {"measure": key, "label": label, "group": group, "expected_sign": sign}
            for method in ("spearman", "kendall"):
                est, lo, hi, n = rank_correlation_interval(x, target, method, n_resamples=n_resamples,
                                                           seed=BOOT_SEED, strata=strata)
                row.update({method: est, f"{method}_low": lo, f"{method}_high": hi, "n": n})
            rows.append(row)
    return rows


def _ci(row: dict, method: str) -> str:
    est = row[method]
    if math.isnan(est):
        return "–"
    return f"{est:+.2f} [{row[method + '_low']:+.2f}, {row[method + '_high']:+.2f}]"


def correlation_table(rows: Sequence[dict]) -> str:
    """Markdown: one line per measure and group."""
    lines = ["| measure | runs | n | Spearman ρ [95 % CI] | Kendall τ_b [95 % CI] | sign its reading predicts |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['label']} | {r['group']} | {r['n']} | {_ci(r, 'spearman')} | {_ci(r, 'kendall')} "
                     f"| {'−' if r['expected_sign'] < 0 else '+'} |")
    return "\n".join(lines)


def _reading(row: dict) -> tuple[str, str]:
    """(verdict, why) of one η_est row: the sign its interval of Spearman's ρ excludes."""
    lo, hi = row["spearman_low"], row["spearman_high"]
    if hi < 0:
        return "**holds**", "lower η_est goes with higher extrapolation success, and the interval excludes 0"
    if lo > 0:
        return "**contradicted**", "higher η_est goes with higher extrapolation success, and the interval excludes 0"
    return "**not supported**", "the interval of the rank correlation includes 0"


def _where_it_comes_from(rows: Sequence[dict], pooled_verdict: str) -> str:
    """Whether the pooled reading survives ranking within architectures and among the runs
    that interpolate (a sentence; empty without those rows)."""
    def find(group: str) -> dict | None:
        return next((r for r in rows if r["measure"] == "eta_est" and r["group"] == group
                     and not math.isnan(r["spearman"])), None)

    within, interp = find(WITHIN), find("interp CdS ≥ 95 %")
    if within is None:
        return ""
    within_verdict = _reading(within)[0]
    text = (f" Ranked only against runs of the same architecture (the run-weighted mean of the "
            f"within-architecture ρ), ρ = {_ci(within, 'spearman')}, n = {within['n']}")
    if interp is not None:
        text += f"; over the runs that interpolate (interp CdS ≥ 95 %), ρ = {_ci(interp, 'spearman')}, n = {interp['n']}"
    if pooled_verdict != "**not supported**" and within_verdict == "**not supported**":
        text += (". So the pooled association is a difference *between* architectures (which "
                 "architecture a run is sets both its feature scale and how far it extrapolates); "
                 "between policies of one architecture, η_est does not rank extrapolation")
    elif within_verdict == pooled_verdict:
        text += f": the same reading ({within_verdict.strip('*')}) within architectures"
    else:
        text += f": within architectures it reads {within_verdict.strip('*')}"
    return text + "."


def vc_verdict(rows: Sequence[dict]) -> str:
    """The paper's claim "the VC ranking predicts the extrapolation ranking", pooled, and
    whether the pooled reading survives ranking within each architecture."""
    row = next((r for r in rows if r["measure"] == "eta_est" and r["group"] == "all runs"), None)
    if row is None or math.isnan(row["spearman"]):
        return "**Not yet decided**: too few runs with measures."
    verdict, why = _reading(row)
    best = [r for r in rows if r["group"] == "all runs" and not math.isnan(r["spearman"])]
    best.sort(key=lambda r: -r["expected_sign"] * r["spearman"])
    top = best[0] if best else None
    lead = (f" The measure whose own reading predicts best, pooled: {top['label']} "
            f"(ρ = {_ci(top, 'spearman')}, n = {top['n']}).") if top else ""
    return (f"The paper's claim *the VC ranking predicts the extrapolation ranking*, over the {row['n']} pooled "
            f"runs: {verdict} (Spearman ρ = {_ci(row, 'spearman')}; {why}).{_where_it_comes_from(rows, verdict)}"
            f"{lead}")


def reparam_rows(runs: Sequence) -> list[dict]:
    """Per run with a Linear + ReLU feature layer: η_est, radius and margin of its policy
    rescaled by s = 0.1, 1, 10 and by seeded per-unit factors (the logits do not change)."""
    rows = []
    for r in pooled(runs):
        m = read_measures(r.path)
        if "reparam_10_eta_est" not in m:
            continue
        row = {"run": f"{r.protocol}/{r.name}/seed{r.seed}", "arch": r.arch}
        for tag, prefix in (("0.1", "reparam_0.1_"), ("1", ""), ("10", "reparam_10_"), ("per_unit", "reparam_per_unit_")):
            for what in ("eta_est", "radius", "margin"):
                row[f"{what}@{tag}"] = m[f"{prefix}{what}"]
        row["eta_est_radius@1"], row["eta_est_radius@10"] = m["eta_est_radius"], m["reparam_10_eta_est_radius"]
        row["eta_est_per_unit@1"] = m["eta_est_per_unit"]
        row["eta_est_per_unit@per_unit"] = m["reparam_per_unit_eta_est_per_unit"]
        row["max_logit_change"] = max(m[f"reparam_{t}_max_logit_change"] for t in ("0.1", "10", "per_unit"))
        rows.append(row)
    return rows


def _median_range(values: Sequence[float], digits: int = 1) -> str:
    arr = np.asarray(values, dtype=np.float64)
    return f"{np.median(arr):,.{digits}f} [{arr.min():,.{digits}f}, {arr.max():,.{digits}f}]"


def reparam_table(rows: Sequence[dict]) -> str:
    """Markdown: per arch, the median [min, max] over its runs of each rescaled figure."""
    by_arch = defaultdict(list)
    for r in rows:
        by_arch[r["arch"]].append(r)
    cols = [("η_est, s = 0.1", "eta_est@0.1", 1), ("η_est, s = 1", "eta_est@1", 1), ("η_est, s = 10", "eta_est@10", 1),
            ("η_est, per-unit s_j", "eta_est@per_unit", 1), ("radius, s = 1", "radius@1", 2),
            ("margin, s = 0.1 / 1 / 10", None, 3), ("η_est unit radius, s = 1 → 10", None, 1),
            ("η_est standardized, s = 1 → s_j", None, 1)]
    lines = ["| arch | runs | " + " | ".join(c for c, _, _ in cols) + " | largest logit change |",
             "|---|---|" + "---|" * (len(cols) + 1)]
    for arch, members in sorted(by_arch.items()):
        cells = []
        for _, key, digits in cols[:5]:
            cells.append(_median_range([m[key] for m in members], digits))
        cells.append(" / ".join(f"{np.median([m[f'margin@{t}'] for m in members]):.3f}" for t in ("0.1", "1", "10")))
        cells.append(" → ".join(f"{np.median([m[k] for m in members]):,.1f}" for k in ("eta_est_radius@1", "eta_est_radius@10")))
        cells.append(" → ".join(f"{np.median([m[k] for m in members]):,.1f}"
                                for k in ("eta_est_per_unit@1", "eta_est_per_unit@per_unit")))
        largest = max(m["max_logit_change"] for m in members)
        lines.append(f"| {arch} | {len(members)} | " + " | ".join(cells) + f" | {largest:.1e} |")
    return "\n".join(lines)


def bounded_radius_lines(runs: Sequence) -> list[str]:
    """The radius of the archs whose features are bounded (LSTM, GRU: |Ψ_j| < 1)."""
    out = []
    for arch in ("lstm", "gru"):
        radii = [read_measures(r.path)["radius"] for r in pooled(runs) if r.arch == arch]
        if radii:
            bound = math.sqrt(128.0)
            out.append(f"- `{arch}`: radius {_median_range(radii, 2)} over {len(radii)} runs; its features are "
                       f"bounded in (−1, 1)¹²⁸, so R < √128 ≈ {bound:.1f} whatever it learns, while a ReLU layer's "
                       "radius has no bound.")
    return out


def solved_fractions(runs: Sequence) -> list[dict]:
    """Per (protocol, name): seeds whose extrapolation cul-de-sac success is >= 95 %, with a
    Wilson 95 % interval (the outcome is bimodal: a seed solves the long U or turns back)."""
    by = defaultdict(list)
    for r in runs:
        if r.episodes:
            by[(r.protocol, r.name)].append(_success(r, "extrap"))
    rows = []
    for (protocol, name), values in sorted(by.items()):
        k, n = sum(v >= SOLVED for v in values), len(values)
        lo, hi = wilson_interval(k, n)
        rows.append({"protocol": protocol, "name": name, "solved": k, "seeds": n, "low": 100 * lo, "high": 100 * hi})
    return rows


def solved_table(rows: Sequence[dict]) -> str:
    lines = ["| protocol | model | seeds with extrap CdS success ≥ 95 % | fraction [Wilson 95 %] |", "|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['protocol']} | {r['name']} | {r['solved']} of {r['seeds']} | "
                     f"{100 * r['solved'] / r['seeds']:.0f} % [{r['low']:.0f}, {r['high']:.0f}] |")
    return "\n".join(lines)


def scatter(runs: Sequence, key: str, label: str, log_x: bool, path: Path) -> Path | None:
    """One measure against extrapolation cul-de-sac success, a dot per run, by arch."""
    members = pooled(runs)
    pts = [(read_measures(r.path).get(key, math.nan), _success(r, "extrap"), r.arch) for r in members]
    pts = [p for p in pts if math.isfinite(p[0]) and (not log_x or p[0] > 0)]
    if len(pts) < 2:
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.0, 3.6))
    for arch in sorted({a for _, _, a in pts}):
        xs = [x for x, _, a in pts if a == arch]
        ys = [y for _, y, a in pts if a == arch]
        ax.scatter(xs, ys, s=18, label=arch, color=COLOURS.get(arch, "black"), alpha=0.8)
    if log_x:
        ax.set_xscale("log")
    ax.set_xlabel(label)
    ax.set_ylabel(TARGET)
    ax.set_ylim(-3, 103)
    ax.legend(fontsize=7, loc="best")
    return _save(fig, path)


def write_csvs(out: Path, rows: Sequence[dict], reparam: Sequence[dict]) -> list[Path]:
    from memnav_rl.evaluation import write_rows_csv

    written = []
    if rows:
        written.append(write_rows_csv(rows, Path(out) / "measures_correlations.csv"))
    if reparam:
        written.append(write_rows_csv(reparam, Path(out) / "reparametrization.csv"))
    return written


def section(runs: Sequence, out: Path, doc: Path, rel) -> list[str]:
    """The report's section on the generalization measures (markdown lines)."""
    members = pooled(runs)
    md = ["## What η_est measures, and which measure predicts extrapolation", ""]
    if not members:
        return [*md, "No run has its `measures.csv` yet (`python recipes/reproduce_paper.py measure`).", ""]
    rows = correlation_rows(runs)
    reparam = reparam_rows(runs)
    write_csvs(out, rows, reparam)
    codes = sorted({str(r.status.get("code", "?")) for r in members})
    md += [f"Pooled: {len(members)} trained policies with `measures.csv` (each policy once), code version(s) "
           f"{', '.join(f'`{c}`' for c in codes)}. Measures on the paper's data set (100 expert-driven episodes on "
           "the training maps), from each run's committed `policy.pt`; the target is the run's extrapolation "
           "cul-de-sac success (mean of three draws).", "",
           "### η_est is not a property of the policy", "",
           "Each policy whose last upstream layer is Linear + ReLU, rescaled unit by unit (s > 0 on that layer, "
           "1/s on the readout's columns): its logits do not change (last column), its η_est does.", "",
           reparam_table(reparam), "", *bounded_radius_lines(runs), "",
           "### Which measure predicts extrapolation", "",
           vc_verdict(rows), "",
           correlation_table(rows), ""]
    figs = []
    for key, label, log_x, _ in MEASURES:
        path = scatter(runs, key, label, log_x, Path(out) / "figures" / "measures" / f"{key}.png")
        if path is not None:
            figs.append(f"![{label}]({rel(path, doc)})")
    md += [" ".join(figs), "", "### Seeds that solve the long cul-de-sacs", "",
           solved_table(solved_fractions(runs)), ""]
    return md
