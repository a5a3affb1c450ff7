"""The paper's claims, each judged on one protocol's runs by a stated rule
(:func:`claims`), the rank correlation between η_est and extrapolation success behind the
VC claims, and the likeliest reason where a claim does not hold here.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Sequence

from memnav_rl.evaluation import seed_interval

from ._format import _bounds, _fmt
from .protocols import ARCHS
from .runs import RunResult, _nanmean, run_eta, run_metrics


def rank_correlation(runs: Sequence[RunResult], protocol: str) -> dict:
    """Spearman and Kendall between η_est and extrapolation success over (arch, seed) runs."""
    from scipy.stats import kendalltau, spearmanr

    chosen = [r for r in runs if r.protocol == protocol and r.name in ARCHS and r.vc]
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


def _arch_stat(runs, protocol, arch, test_set, kind, metric):
    vals = [run_metrics(r, test_set, kind)[metric] for r in runs if r.protocol == protocol and r.name == arch]
    return seed_interval(vals, bounds=_bounds(metric)), len(vals)


def claims(runs: Sequence[RunResult], protocol: str) -> list[dict]:
    """The paper's claims, each judged on ``protocol``'s runs by a stated rule."""
    have = {r.name for r in runs if r.protocol == protocol}
    if not set(ARCHS) <= have:
        return []
    s = {a: _arch_stat(runs, protocol, a, "extrap", "cul_de_sac", "success")[0] for a in ARCHS}
    si = {a: _arch_stat(runs, protocol, a, "interp", None, "success")[0] for a in ARCHS}
    si_cds = {a: _arch_stat(runs, protocol, a, "interp", "cul_de_sac", "success")[0] for a in ARCHS}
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
    best = max(ARCHS, key=lambda a: s[a][0])
    overlap = [a for a in ARCHS if a != "dnc_reg" and math.isfinite(s["dnc_reg"][1])
               and s[a][2] >= s["dnc_reg"][1]]
    ratio_ok = math.isfinite(ratio[0]) and abs(ratio[0] - 1.0) <= 0.05
    if best == "dnc_reg" and not overlap and ratio_ok:
        verdict = "reproduced"
    elif best == "dnc_reg" or (s["dnc_reg"][0] >= max(s[a][0] for a in ARCHS) - 5):
        verdict = "partly"
    else:
        verdict = "not reproduced"
    out.append({
        "claim": "The regularized DNC generalizes best on extrapolation, with an A* ratio ≈ 1",
        "rule": "dnc_reg has the highest mean extrap cul-de-sac success, no other arch's interval "
                "reaches its lower bound, and its extrap A* ratio is within 1 ± 0.05 (partly: highest, "
                "or within 5 points of the highest)",
        "evidence": "extrap cul-de-sac success " + ", ".join(f"{a} {s[a][0]:.1f} %" for a in ARCHS)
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
