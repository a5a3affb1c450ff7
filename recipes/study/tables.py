"""The report's markdown tables (the paper's Tables II, III and IV per protocol, per seed,
per test-set draw, the regularization runs, the study's status and wall time) and the
aggregate CSVs beside the runs (``<protocol>/tables_III_IV.csv``, ``<protocol>/table_II.csv``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from memnav_rl.evaluation import seed_interval, write_rows_csv
from memnav_rl.evaluation.paper_tables import ARCH_NAMES, KIND_NAMES, PAPER_RESULTS, PAPER_TABLE_II

from ._format import POSITIVE, _agg, _bounds
from .protocols import NORMS, PROTOCOLS, TEST_DRAWS, TEST_SETS, protocol_runs
from .runs import (
    ACTIONS,
    KINDS,
    METRICS,
    RunResult,
    _float,
    _group,
    _order,
    _sweep_points,
    run_eta,
    run_metrics,
)


def aggregate_rows(runs: Sequence[RunResult], protocol: str) -> list[dict]:
    """Per (arch, test set, map kind): mean and 95 % t interval over seeds, and the paper's."""
    rows = []
    for name, group in _group(runs, protocol).items():
        for test_set in TEST_SETS:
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


def _status_lines(out: Path, runs: Sequence[RunResult]) -> list[str]:
    lines = ["| protocol | runs done | runs planned | not yet run |", "|---|---|---|---|"]
    done = {(r.protocol, r.name, r.seed) for r in runs}
    for protocol in PROTOCOLS:
        planned = protocol_runs(protocol)
        missing = [r for r in planned if (r.protocol, r.name, r.seed) not in done]
        names = ", ".join(f"{r.name}/s{r.seed}" for r in missing[:12]) + (" …" if len(missing) > 12 else "")
        lines.append(f"| {protocol} | {len(planned) - len(missing)} | {len(planned)} | {names or '–'} |")
    return lines


def _norm_table(runs: Sequence[RunResult]) -> str:
    lines = ["| normalisation at λ = 0.1 | seed | val. success (train maps, best) | interp CdS success (%) "
             "| extrap CdS success (%) | extrap CdS class. acc (%) | η_est |", "|---|---|---|---|---|---|---|"]
    for r in sorted((r for r in runs if r.protocol == "reg_norm"), key=lambda r: NORMS.index(r.variant.get("l2_norm", "sum"))):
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
    lines = ["| Model | test set | " + " | ".join(f"draw {d}: success (%)" for d in TEST_DRAWS)
             + " | spread (max − min) |", "|---|---|" + "---|" * (len(TEST_DRAWS) + 1)]
    for name in _order(groups):
        for test_set in TEST_SETS:
            means = [seed_interval([run_metrics(r, test_set, None, d)["success"] for r in groups[name]])[0]
                     for d in TEST_DRAWS]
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


def write_aggregates(out: Path, runs: Sequence[RunResult]) -> list[Path]:
    written = []
    for protocol in ("fast", "paper"):
        if any(r.protocol == protocol for r in runs):
            written.append(write_rows_csv(aggregate_rows(runs, protocol), out / protocol / "tables_III_IV.csv"))
            written.append(write_rows_csv(vc_rows(runs, protocol), out / protocol / "table_II.csv"))
    return written
