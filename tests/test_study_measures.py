"""recipes/study/measures.py: the pooled analysis of the generalization measures, on
synthetic runs whose answers are known (a measure built to predict, one built not to)."""

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import kendalltau, spearmanr
from study import measures as study_measures
from study.runs import RunResult, run_metrics

from memnav_rl.evaluation.confidence import rank_correlation_interval


def _run(tmp: Path, protocol: str, arch: str, seed: int, extrap: float, interp: float, measures: dict):
    run_dir = tmp / protocol / arch / f"seed{seed}"
    run_dir.mkdir(parents=True)
    (run_dir / "measures.csv").write_text(
        "measure,value\n" + "".join(f"{k},{v!r}\n" for k, v in measures.items()))
    episodes = []
    for test_set, rate in (("extrap", extrap), ("interp", interp)):
        for i in range(20):  # 20 cul-de-sac episodes per draw, `rate` % of them successful
            episodes.append({"test_set": test_set, "draw": 0, "kind": "cul_de_sac", "length": 20,
                             "success": i < round(rate / 5), "class_accuracy": 1.0, "astar_ratio": 1.0})
    return RunResult(protocol, arch, arch, seed, {"code": "abc1234"}, episodes, [], path=run_dir)


@pytest.fixture
def runs(tmp_path):
    rng = np.random.default_rng(0)
    out = []
    for seed in range(12):
        for arch, level in (("lstm", 60.0), ("dnc_reg", 80.0)):
            extrap = float(np.clip(level + rng.normal() * 15, 0, 100)) // 5 * 5
            m = {key: float(rng.normal()) for key, *_ in study_measures.MEASURES}
            m["eta_est"] = 1000.0 - 5 * extrap + rng.normal()  # lower η, higher success
            m["weight_norm"] = float(rng.normal())  # unrelated
            out.append(_run(tmp_path, "fast", arch, seed, extrap, 100.0 if seed % 3 else 90.0, m))
    return out


def test_correlations_match_scipy_and_name_their_groups(runs):
    rows = study_measures.correlation_rows(runs, n_resamples=300)
    pooled = {r["measure"]: r for r in rows if r["group"] == "all runs"}
    eta = [study_measures.read_measures(r.path)["eta_est"] for r in runs]
    target = [run_metrics(r, "extrap", "cul_de_sac")["success"] for r in runs]
    assert pooled["eta_est"]["n"] == 24
    assert pooled["eta_est"]["spearman"] == pytest.approx(spearmanr(eta, target)[0], abs=1e-12)
    assert pooled["eta_est"]["kendall"] == pytest.approx(kendalltau(eta, target)[0], abs=1e-12)
    assert pooled["eta_est"]["spearman_high"] < -0.9  # built to predict: the interval says so
    assert pooled["weight_norm"]["spearman_low"] < 0 < pooled["weight_norm"]["spearman_high"]
    groups = {r["group"] for r in rows}
    assert groups == {"all runs", "arch = dnc_reg", "arch = lstm", "interp CdS ≥ 95 %", study_measures.WITHIN}
    interp = next(r for r in rows if r["group"] == "interp CdS ≥ 95 %" and r["measure"] == "eta_est")
    assert interp["n"] == 16  # seeds 1, 2, 4, 5, ... of both archs
    within = next(r for r in rows if r["group"] == study_measures.WITHIN and r["measure"] == "eta_est")
    by_arch = [spearmanr([e for e, r in zip(eta, runs) if r.arch == a],
                         [t for t, r in zip(target, runs) if r.arch == a])[0] for a in ("lstm", "dnc_reg")]
    assert within["n"] == 24
    assert within["spearman"] == pytest.approx(sum(by_arch) / 2, abs=1e-12)  # 12 runs each
    verdict = study_measures.vc_verdict(rows)
    assert "**holds**" in verdict and "the same reading (holds) within architectures" in verdict


def test_verdict_names_a_pooled_correlation_that_is_only_between_architectures(tmp_path):
    """FF runs: high η_est and low extrapolation; LSTM runs: low η_est, high extrapolation;
    inside each architecture η_est is drawn independently of the outcome."""
    rng = np.random.default_rng(1)
    runs = []
    for seed in range(10):
        for arch, eta, level in (("ff", 5000.0, 20.0), ("lstm", 500.0, 80.0)):
            m = {key: float(rng.normal()) for key, *_ in study_measures.MEASURES}
            m["eta_est"] = eta * float(np.exp(rng.normal()))
            extrap = float(np.clip(level + 10 * rng.normal(), 0, 100)) // 5 * 5
            runs.append(_run(tmp_path, "fast", arch, seed, extrap, 100.0, m))
    rows = study_measures.correlation_rows(runs, n_resamples=300)
    row = {r["group"]: r for r in rows if r["measure"] == "eta_est"}
    assert row["all runs"]["spearman_high"] < 0
    assert row[study_measures.WITHIN]["spearman_low"] < 0 < row[study_measures.WITHIN]["spearman_high"]
    verdict = study_measures.vc_verdict(rows)
    assert "**holds**" in verdict
    assert "the pooled association is a difference *between* architectures" in verdict


def test_an_alias_is_pooled_once(runs, tmp_path):
    link = tmp_path / "confirm" / "lstm"
    link.mkdir(parents=True)
    (link / "seed0").symlink_to(runs[0].path, target_is_directory=True)
    twin = RunResult("confirm", "lstm", "lstm", 0, {}, runs[0].episodes, [], path=link / "seed0")
    assert len(study_measures.pooled([*runs, twin])) == len(runs)


def test_solved_fractions_with_wilson_intervals(runs):
    rows = {(r["protocol"], r["name"]): r for r in study_measures.solved_fractions(runs)}
    lstm = rows[("fast", "lstm")]
    k = sum(run_metrics(r, "extrap", "cul_de_sac")["success"] >= 95 for r in runs if r.arch == "lstm")
    assert (lstm["solved"], lstm["seeds"]) == (k, 12)
    assert lstm["low"] <= 100 * k / 12 <= lstm["high"]


def test_rank_correlation_interval_against_scipy_and_by_hand():
    rng = np.random.default_rng(3)
    x, y = rng.normal(size=30), rng.normal(size=30)
    y[:5] = y[5]  # ties
    rho, lo, hi, n = rank_correlation_interval(x, y)
    assert rho == pytest.approx(spearmanr(x, y)[0], abs=1e-12) and lo < rho < hi and n == 30
    tau = rank_correlation_interval(x, y, "kendall")[0]
    assert tau == pytest.approx(kendalltau(x, y)[0], abs=1e-12)
    # NaN pairs dropped; inf ranks last
    est, _, _, n = rank_correlation_interval([1.0, 2.0, math.nan, math.inf], [1.0, 2.0, 3.0, 4.0])
    assert n == 3 and est == pytest.approx(1.0)
    # two infinities are a tie, as scipy reads them
    x_inf, y_inf = [1.0, math.inf, math.inf, 2.0, 0.5], [1.0, 3.0, 4.0, 2.0, 0.0]
    tau = rank_correlation_interval(x_inf, y_inf, "kendall")[0]
    assert tau == pytest.approx(kendalltau(x_inf, y_inf)[0], abs=1e-12)
    assert math.isnan(rank_correlation_interval([1.0, 1.0, 1.0], [1.0, 2.0, 3.0])[0])
    with pytest.raises(ValueError, match="method"):
        rank_correlation_interval(x, y, "pearson")
