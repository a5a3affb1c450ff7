"""The regularization question in words: which λ each sweep picks (:func:`sweep_choice`),
whether the gain over λ = 0 survives the seed spread, the choice of normalisation, and the
front door's dnc_reg default on the fresh seeds of the ``confirm`` protocol.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from memnav_rl.evaluation import seed_interval
from memnav_rl.evaluation.paper_tables import ARCH_NAMES

from ._format import _agg, _fmt, _welch
from .protocols import (
    ARCHS,
    CONFIRM_SEEDS,
    FAST_DNC_REG_L2,
    L2_SWEEP,
    NORMS,
    PAPER_L2_NORM,
    default_l2,
    protocol_runs,
)
from .runs import RunResult, _extrap_cds, _group, _order, _sweep_points, run_metrics


def sweep_choice(runs: Sequence[RunResult], protocol: str, arch: str, reference: str | None = None,
                 min_interp: float = 95.0, default: float | None = None) -> dict:
    """The λ of a sweep with the highest mean extrapolation cul-de-sac success, among the λ
    whose every seed keeps interpolation (cul-de-sac success ≥ ``min_interp`` %), tested
    against λ = 0 and against the ``fast`` protocol's ``reference`` arch (Welch's t over
    seeds, two-sided).

    Returns ``{"complete", "best", "seeds", "by_lambda": {λ: (mean, lo, hi, n)},
    "eligible", "vs": {name: {"mean", "lo", "hi", "n", "diff", "p"}}}``; ``best`` is
    ``None`` while no λ > 0 has a finished seed. ``p_adjusted`` is Bonferroni's, ``p`` times
    the number of eligible λ: the best λ is picked from the same runs it is tested on.
    With ``default`` (a λ of the sweep, e.g. the front door's), ``vs`` also holds the best
    against that λ's own seeds, under ``"the default λ = <default>"``, unless it is the best.
    """
    points = _sweep_points(runs, protocol, arch)
    planned = {r.key for r in protocol_runs(protocol)}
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
    if default is not None and not math.isclose(default, best):
        others[_default_name(default)] = _extrap_cds(points.get(float(default), []))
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


def dnc_reg_l2_label(group: Sequence[RunResult]) -> str:
    """The penalty the ``fast`` dnc_reg runs of ``group`` trained with, in words: the earlier
    default (``FAST_DNC_REG_L2``: named in a run's overrides, or the front door's default
    when the run was made, for the runs made before runs kept their ``policy.pt``), or the
    front door's default of today (the study that keeps every policy)."""
    earlier = {r.seed for r in group if set(FAST_DNC_REG_L2) <= set(r.overrides)
               or r.path is None or not (r.path / "policy.pt").is_file()}
    pinned = dict(o.split("=", 1) for o in FAST_DNC_REG_L2)
    old = f"λ = {float(pinned['loss.l2_lambda']):g} under `{pinned['loss.l2_norm']}` (the earlier default)"
    lam, norm = default_l2()
    now = f"λ = {lam:g} under `{norm}` (the front door's default)"
    if len(earlier) == len(group):
        return old
    if not earlier:
        return now
    return f"{old} on seeds {sorted(earlier)}, {now} on the others"


def _default_name(default: float) -> str:
    return f"the default λ = {default:g}"


def default_stands(choice: dict, default: float) -> bool:
    """Whether a sweep's :func:`sweep_choice` (made with ``default=``) leaves the default
    where it is: the default is the best λ, or the best's gain over the default's own seeds
    is not significant at the 5 % level after Bonferroni. A default moves on evidence
    that survives the seed spread, not on the best mean. ``False`` while the sweep has no
    best λ, where the default is not eligible (it loses interpolation on a seed), or where
    it has no spread to compare with."""
    best = choice.get("best")
    if best is None or not any(math.isclose(default, lam) for lam in choice["eligible"]):
        return False  # no choice yet, or a default that loses interpolation on a seed
    if math.isclose(default, best):
        return True
    v = choice["vs"].get(_default_name(default))
    if v is None or not math.isfinite(v["p"]):
        return False
    return not (v["p_adjusted"] < 0.05 and v["diff"] > 0)


def _choice_lines(runs: Sequence[RunResult]) -> list[str]:
    """Why the paper protocol and the sweeps use ``PAPER_L2_NORM``, from the reg_norm runs."""
    lines = ["### The choice of normalisation and of dnc_reg's default", ""]
    norm_runs = {r.variant.get("l2_norm"): r for r in runs if r.protocol == "reg_norm"}
    if not norm_runs:
        return [*lines, "No reg_norm run has finished yet.", ""]
    learned, stalled = [], []
    for norm in NORMS:
        r = norm_runs.get(norm)
        if r is None:
            continue
        interp = run_metrics(r, "interp", "cul_de_sac")["success"]
        (learned if interp >= 95.0 else stalled).append(f"`{norm}` ({interp:.1f} % interp cul-de-sac success)")
    missing = [f"`{n}`" for n in NORMS if n not in norm_runs]
    lines.append(
        "The paper's regularized DNC reached 100 % on interpolation, so its λ = 0.1 must be a penalty "
        "under which the net still learns. At λ = 0.1, one seed each: "
        + (f"learned: {', '.join(learned)}; " if learned else "")
        + (f"did not learn the task: {', '.join(stalled)}" if stalled else "every reading learned")
        + (f"; not yet run: {', '.join(missing)}" if missing else "") + "."
    )
    from memnav_rl.modules import make_policy

    group = sum(p.numel() for p in make_policy("dnc_reg").regularized_parameters())
    lines += ["", f"The study keeps `{PAPER_L2_NORM}` (λ·mean θ² over the group) for the paper protocol "
              "and the sweeps: it is the reading under which the paper's λ = 0.1 trains, and RMSProp (the "
              "paper's optimizer) has no decoupled form in torch. Under it λ = 0.1 is a light penalty, so the "
              f"sweep runs from {min(L2_SWEEP):g} up to {max(L2_SWEEP):g} (the group holds "
              f"{group:,} parameters, so the fast protocol's λ = 1e-3 under Σθ² is λ ≈ {1e-3 * group:.0f} "
              "under the mean).", ""]
    lines += _sweep_verdict(runs, "reg_sweep", "dnc_reg", "dnc_reg")
    lines += _confirm_lines(runs)
    lines += _sweep_verdict(runs, "lstm_reg", "lstm", None)
    return lines


def _confirm_lines(runs: Sequence[RunResult]) -> list[str]:
    """dnc_reg at the front door's default on the fresh seeds of the ``confirm`` protocol,
    against the fast protocol's archs (the sweep's own figure is optimistic: it picked λ)."""
    confirm = [r for r in runs if r.protocol == "confirm"]
    planned = len(protocol_runs("confirm"))
    lam, norm = default_l2()
    head = (f"**Confirmation on fresh seeds** (`confirm`: dnc_reg at the default, λ = {lam:g} under `{norm}`, "
            f"seeds {', '.join(map(str, CONFIRM_SEEDS))}; the sweep picked λ by the extrapolation success of "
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
    # confirm's runs may be fast's own (aliases): a run is not compared with itself
    own = {r.path.resolve() for r in confirm if r.path is not None}
    above, below, significant, level = [], [], [], []
    for name in _order(groups):
        if name not in ARCHS:
            continue
        group = [r for r in groups[name] if r.path is None or r.path.resolve() not in own]
        theirs = _extrap_cds(group)
        if not theirs:
            continue
        p = _welch(mine, theirs)
        diff = float(np.mean(mine) - np.mean(theirs))
        label = ARCH_NAMES[name] + (f", {dnc_reg_l2_label(group)}" if name == "dnc_reg" else "")
        if len(group) < len(groups[name]):
            label += f", without confirm's own {len(groups[name]) - len(group)} runs"
        lines.append(f"| {label} | {len(theirs)} | {_agg(theirs, metric='success')} "
                     f"| {diff:+.1f} | {'–' if not math.isfinite(p) else f'{p:.3f}'} |")
        (above if diff > 0 else below).append(label)
        (significant if math.isfinite(p) and p < 0.05 else level).append(label)
    verdict = ("On fresh seeds the default has a higher mean than " + (", ".join(above) or "none of the fast archs")
               + (f", a lower one than {', '.join(below)}" if below else "") + ". "
               + (f"Significant at the 5 % level: against {', '.join(significant)}. " if significant else "")
               + (f"Within the seed spread (p ≥ 0.05): against {', '.join(level)}." if level
                  else "Every difference is significant at the 5 % level."))
    return [*lines, "", verdict.rstrip(), ""]


def _p(v: dict) -> str:
    if not math.isfinite(v["p"]):
        return "p not defined (no spread)"
    return f"Welch's t p = {v['p']:.3f}, {v['p_adjusted']:.3f} after Bonferroni for picking the best λ"


def _sweep_verdict(runs: Sequence[RunResult], protocol: str, arch: str, reference: str | None) -> list[str]:
    """The sweep's choice in words: the best λ, how far it is from λ = 0 (and from the fast
    protocol's ``reference``), whether the front door's default follows it (dnc_reg)."""
    lam, norm = default_l2()
    c = sweep_choice(runs, protocol, arch, reference, default=lam if arch == "dnc_reg" else None)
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
        head = f"dnc_reg's default (`recipes/config/dagger_dnc.yaml`): `loss.l2_lambda={lam:g}`, `loss.l2_norm={norm}`"
        if norm == PAPER_L2_NORM and math.isclose(lam, c["best"]):
            text = (" — the sweep's best λ under the normalisation the study keeps: the best estimate the seeds "
                    "give, an interpolation kept on every seed, and one normalisation for the front door and "
                    "the paper protocol.")
        elif norm == PAPER_L2_NORM and default_stands(c, lam):
            v = c["vs"][_default_name(lam)]
            text = (f" — not the sweep's best (λ = {c['best']:g}), but the best's gain over the default's own "
                    f"{v['n']} seeds, {v['diff']:+.1f} points, is not significant ({_p(v)}), so the default "
                    "stays: a default moves on a gain that survives the seed spread, and the committed runs "
                    "that ran it (`fast`, `confirm`) stay the front door's.")
        else:
            text = (f" — not the sweep's best (λ = {c['best']:g} under `{PAPER_L2_NORM}`), which is "
                    "significantly better or the default has no seeds to compare with: the default should move.")
        lines += [head + text, ""]
    return lines
