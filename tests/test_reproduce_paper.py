"""recipes/reproduce_paper.py and the study's report (recipes/study/: runs, tables, claims, report):
the study's grid, resume, report."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import study
from study.claims import _reason, claims, rank_correlation
from study.regularization import _sweep_verdict, default_stands, sweep_choice
from study.report import HEADLINE_END, HEADLINE_START, write_report
from study.runs import load_runs, run_metrics

from memnav_rl.trainers import load_policy

RECIPES = Path(__file__).resolve().parents[1] / "recipes"

TINY = [
    "--override=collector.mode=single",
    "--override=collector.total_frames=200",
    "--override=env.envs_per_worker=4",
    "--override=env.val_stride=40",
    "--override=logger.validate_every=100",
    "--max-maps=2",
    "--vc-episodes=8",
]


def _recipe(*args: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(RECIPES / "reproduce_paper.py"), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=500, check=False)


@pytest.mark.slow
def test_a_tiny_grid_writes_every_artifact_skips_what_is_done_and_resumes(tmp_path):
    out = tmp_path / "results"
    grid = ["--protocols", "fast", "--archs", "ff", "lstm", "--seeds", "0", "--out", str(out)]
    first = _recipe("run", *grid, *TINY)
    assert first.returncode == 0, first.stdout[-2000:] + first.stderr[-3000:]
    assert "2 runs planned, 0 done, 2 to do" in first.stdout
    for arch in ("ff", "lstm"):
        run_dir = out / "fast" / arch / "seed0"
        status = json.loads((run_dir / "run.json").read_text())
        assert status["state"] == "done" and status["frames"] == 200
        assert status["overrides"][:2] == [f"model.arch={arch}", "env.seed=0"]
        with open(run_dir / "episodes.csv") as fh:
            rows = list(csv.DictReader(fh))
        # 2 test sets x 3 draws x the first 2 maps of each
        assert len(rows) == 12
        assert {(r["test_set"], r["draw"]) for r in rows} == {
            (s, str(d)) for s in ("interp", "extrap") for d in (0, 1, 2)
        }
        with open(run_dir / "vc.csv") as fh:
            assert [r["class"] for r in csv.DictReader(fh)] == ["down", "right", "up", "left"]
        assert (run_dir / "pca.csv").is_file()  # seed 0 keeps Fig. 4's projection
        assert (run_dir / "logs" / "scalars" / "val" / "success.csv").is_file()
        assert (run_dir / "checkpoints" / "best.pt").is_file()

    # A second call finds everything done and trains nothing.
    log = out / "fast" / "ff" / "seed0" / "train.log"
    before = log.read_text()
    second = _recipe("run", *grid, *TINY)
    assert second.returncode == 0 and "2 runs planned, 2 done, 0 to do" in second.stdout
    assert log.read_text() == before

    # A run that stopped before its status said "trained" continues from its last.pt.
    status_path = out / "fast" / "ff" / "seed0" / "run.json"
    status = json.loads(status_path.read_text())
    status.update(state="training", trained=False)
    status_path.write_text(json.dumps(status))
    third = _recipe("run", *grid, *TINY)
    assert third.returncode == 0, third.stderr[-3000:]
    assert "+resume=" in log.read_text().split("$ ")[-1]
    assert json.loads(status_path.read_text())["state"] == "done"

    # The report and the zoo from those runs.
    doc = tmp_path / "reproduction.md"
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n{HEADLINE_START}\nold\n{HEADLINE_END}\nrest\n")
    report = _recipe("report", "--out", str(out), "--doc", str(doc), "--readme", str(readme))
    assert report.returncode == 0, report.stderr[-3000:]
    new_readme = readme.read_text()
    assert "old" not in new_readme and new_readme.endswith("rest\n")
    assert "| fast | LSTM | 1 |" in new_readme and "(reproduction.md)" in new_readme
    text = doc.read_text()
    assert "| FF | Cul-de-sac | 1 |" in text and "| LSTM | Parallel Walls | 1 |" in text
    assert (out / "fast" / "tables_III_IV.csv").is_file() and (out / "figures" / "fig5_fast.png").is_file()
    zoo = _recipe("zoo", "--out", str(out))
    assert zoo.returncode == 0, zoo.stderr[-3000:]
    policy, config = load_policy(out / "zoo" / "fast_lstm.pt")
    assert policy.arch == "lstm" and config["model"]["arch"] == "lstm"


def test_an_unknown_run_is_refused_with_exit_2(tmp_path):
    res = _recipe("one", "fast", "transformer", "0", "--out", str(tmp_path))
    assert res.returncode == 2
    assert "no run fast/transformer/seed0 in the study" in res.stderr


def test_the_plan_lists_each_protocol_and_selects_archs_and_seeds():
    runs = study.plan(["fast", "paper"], archs=["dnc"], seeds=[0, 2])
    assert [r.key for r in runs] == ["fast/dnc/seed0", "fast/dnc/seed2", "paper/dnc/seed0", "paper/dnc/seed2"]
    paper = runs[2]
    assert "preset=paper" in paper.overrides and paper.frames == 1_000_000
    assert len(study.protocol_runs("fast")) == 50 and len(study.protocol_runs("reg_sweep")) == 15
    with pytest.raises(ValueError, match=r"archs must come from .*got \['no_such_arch'\]"):
        study.plan(["fast"], archs=["no_such_arch"])


# ----------------------------------------------------------------- the report, on fixtures
def _write_run(out: Path, arch: str, seed: int, interp_cds: list[bool], extrap_cds: list[bool],
               eta: float, radius: float, protocol: str = "fast", name: str | None = None,
               variant: dict | None = None) -> None:
    """A finished run: per draw the same episodes; parallel walls all succeed."""
    name = name or arch
    run_dir = out / protocol / name / f"seed{seed}"
    run_dir.mkdir(parents=True)
    status = {"state": "done", "protocol": protocol, "name": name, "arch": arch, "seed": seed,
              "frames": 300000, "train_wall_s": 100.0, "eval_wall_s": 5.0, "vc_wall_s": 1.0,
              "overrides": [], "variant": variant or {}, "code": "abc1234",
              "hardware": {"cpus": 2, "processor": "x86_64", "torch": "2.13.0"}}
    (run_dir / "run.json").write_text(json.dumps(status))
    fields = ["test_set", "draw", "kind", "length", "success", "class_accuracy", "astar_ratio"]
    with open(run_dir / "episodes.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        for test_set, cds, length in (("interp", interp_cds, 5), ("extrap", extrap_cds, 60)):
            for draw in (0, 1, 2):
                for ok in cds:
                    w.writerow(dict(test_set=test_set, draw=draw, kind="cul_de_sac", length=length,
                                    success=ok, class_accuracy=1.0 if ok else 0.5,
                                    astar_ratio=1.0 if ok else ""))
                w.writerow(dict(test_set=test_set, draw=draw, kind="parallel_walls", length=length,
                                success=True, class_accuracy=1.0, astar_ratio=1.0))
    with open(run_dir / "vc.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=["model", "radius", "class", "eta_est", "margin",
                                           "n_support", "train_error_pct"])
        w.writeheader()
        for action in ("down", "right", "up", "left"):
            w.writerow(dict(model=arch, radius=radius, **{"class": action}, eta_est=eta, margin=0.5,
                            n_support=10, train_error_pct=1.0))


def test_the_report_turns_fixture_csvs_into_the_expected_tables_and_verdicts(tmp_path):
    out = tmp_path / "results"
    T1 = 12.706205  # t_{0.975, 1}: two seeds
    # FF: interp cul-de-sac success 1/2 and 2/2 over the two seeds -> 50 % and 100 %
    _write_run(out, "ff", 0, [True, False], [False, False], 900.0, 30.0)
    _write_run(out, "ff", 1, [True, True], [False, False], 1100.0, 34.0)
    for arch, eta in (("lstm", 100.0), ("dnc", 300.0), ("dnc_reg", 10.0)):
        for seed in (0, 1):
            extrap = [True, True] if arch != "dnc" else [True, False]
            _write_run(out, arch, seed, [True, True], extrap, eta + seed, 5.0)
    doc = write_report(out, tmp_path / "docs" / "reproduction.md")
    text = doc.read_text()
    # By hand: seeds at 50 and 100 %, mean 75, s = 35.355, half-width t·s/√2 = 317.7: the
    # t interval [-242.7, 392.7] leaves 0–100 % on both sides and is clipped to it.
    half = T1 * 35.35533905932738 / 2**0.5
    low, high = min(max(75 - half, 0.0), 100.0), max(min(75 + half, 100.0), 0.0)
    assert f"| FF | Cul-de-sac | 2 | 75.0 [{low:.1f}, {high:.1f}] |" in text
    # equal seeds: a zero-width interval; the paper's numbers beside ours
    assert "| LSTM | Parallel Walls | 2 | 100.0 [100.0, 100.0] | 100.0 [100.0, 100.0] | 1.000 [1.000, 1.000] " \
           "| 100.0 / 100.0 / 1.000 |" in text
    assert "| regularized DNC LSTM | 0 | 300,000 | 100.0 / 100.0 | 100.0 / 100.0 | 100.0 | 1.000 | 10.0 | 5.00 |" in text
    # Table II: the radius over seeds and the paper's beside it
    assert "| FF (32.00 [6.59, 57.41]; paper 37.2) | η_est | 1000.0 [0.0, 2270.6] (paper 8558.6) |" in text
    verdicts = {c["claim"]: c["verdict"] for c in claims(load_runs(out), "fast")}
    assert verdicts["FF fails on cul-de-sacs (interpolation cul-de-sac success far below the memory nets)"] == "reproduced"
    assert verdicts["The memory nets reach 100 % success on interpolation"] == "reproduced"
    assert verdicts["The VC ranking is regularized DNC < LSTM < DNC < FF"] == "reproduced"
    # dnc_reg and lstm tie at 100 %: best, but not alone above the others' intervals
    assert verdicts["The regularized DNC generalizes best on extrapolation, with an A* ratio ≈ 1"] == "partly"
    assert verdicts["The DNC overfits: about 55 % extrapolation success, below the LSTM and the regularized DNC"] == "reproduced"
    rc = rank_correlation(load_runs(out), "fast")
    assert rc["n"] == 8 and rc["vc_order"] == ["dnc_reg", "lstm", "dnc", "ff"]
    assert rc["spearman"] < 0


def test_the_report_names_the_verdicts_that_changed_from_an_earlier_study(tmp_path):
    # earlier study: one seed each, the FF solves its cul-de-sacs (the claim does not hold);
    # now: two seeds, the FF fails them (it holds). The other claims read the same.
    earlier, out = tmp_path / "earlier", tmp_path / "results"
    for root, ff_hits, seeds in ((earlier, [True, True], (0,)), (out, [False, False], (0, 1))):
        for seed in seeds:
            _write_run(root, "ff", seed, ff_hits, [False, False], 900.0, 30.0)
            for arch, eta in (("lstm", 100.0), ("dnc", 300.0), ("dnc_reg", 10.0)):
                _write_run(root, arch, seed, [True, True], [True, True], eta + seed, 5.0)
    text = write_report(out, tmp_path / "doc.md", earlier=earlier).read_text()
    claim = "FF fails on cul-de-sacs (interpolation cul-de-sac success far below the memory nets)"
    assert f"| {claim} | **reproduced** |" in text
    assert "| not reproduced (4 runs) → changed |" in text  # 4 archs x 1 seed
    assert f"Verdicts that changed with more seeds: *{claim}*: not reproduced on 4 runs, reproduced on 8" in text
    assert "| reproduced (4 runs) |" in text  # a verdict that stayed: no "changed"
    plain = write_report(out, tmp_path / "plain.md").read_text()
    assert "earlier study" not in plain and "changed with more seeds" not in plain


def test_a_report_compares_with_the_study_its_results_replaced(tmp_path):
    import reproduce_paper

    out = tmp_path / "results"
    out.mkdir()
    assert reproduce_paper.default_earlier(out) is None
    (out / "earlier").mkdir()
    assert reproduce_paper.default_earlier(out) == out / "earlier"
    root = reproduce_paper.ROOT / "results"
    assert reproduce_paper.default_earlier(root / "next") == root  # a study under way


def test_the_fast_dnc_reg_label_names_the_penalty_its_runs_trained_with(tmp_path):
    from study.regularization import dnc_reg_l2_label

    out = tmp_path / "results"
    for seed in range(3):
        _write_run(out, "dnc_reg", seed, _hits(4), _hits(4), 1.0, 1.0)
    runs = load_runs(out)
    lam, norm = study.default_l2()
    earlier = "λ = 0.001 under `sum` (the earlier default)"
    today = f"λ = {lam:g} under `{norm}` (the front door's default)"
    # no policy.pt: runs made before runs kept their policy, at the default of then
    assert dnc_reg_l2_label(runs) == earlier
    for r in runs:  # the study that keeps every policy ran at today's default
        (r.path / "policy.pt").write_bytes(b"")
    assert dnc_reg_l2_label(runs) == today
    runs[1].status["overrides"] = ["model.arch=dnc_reg", *study.FAST_DNC_REG_L2]  # named outright
    assert dnc_reg_l2_label(runs) == f"{earlier} on seeds [1], {today} on the others"
    from study.report import headline

    assert f"| fast | regularized DNC LSTM, {earlier} on seeds [1], {today} on the others | 3 |" in headline(
        runs, "doc.md")


def test_the_confirm_verdict_never_compares_a_run_with_itself_and_names_each_difference(tmp_path):
    from scipy.stats import ttest_ind
    from study.regularization import _confirm_lines

    out = tmp_path / "results"
    reg = {0: 2, 1: 2, 2: 3, 3: 4, 4: 4, 5: 4, 6: 4, 7: 3}  # extrap successes of 4 per seed
    for seed, k in reg.items():
        _write_run(out, "dnc_reg", seed, _hits(4), _hits(k), 1.0, 1.0)
    for seed, k in enumerate((0, 0, 1)):
        _write_run(out, "ff", seed, _hits(4), _hits(k), 1.0, 1.0)
    for seed, k in enumerate((4, 4, 4)):
        _write_run(out, "lstm", seed, _hits(4), _hits(k), 1.0, 1.0)
    for run in study.protocol_runs("confirm"):  # confirm's runs are fast's dnc_reg runs of those seeds
        assert run.alias_of == f"fast/dnc_reg/seed{run.seed}"
        link = out / "confirm" / run.name / f"seed{run.seed}"
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(f"../../fast/dnc_reg/seed{run.seed}")
    text = "\n".join(_confirm_lines(load_runs(out)))
    mine = [100, 100, 100, 100, 75]
    others = {"regularized DNC LSTM": [50, 50, 75], "FF": [0, 0, 25], "LSTM": [100, 100, 100]}
    # the fast dnc_reg row holds only the seeds confirm does not share, 3 of 8
    assert "without confirm's own 5 runs | 3 | 58.3" in text
    for name, theirs in others.items():
        diff = sum(mine) / 5 - sum(theirs) / 3
        p = ttest_ind(mine, theirs, equal_var=False).pvalue
        row = next(line for line in text.splitlines() if line.startswith(f"| {name}"))
        assert f"| {diff:+.1f} | {p:.3f} |" in row
    p_ff = ttest_ind(mine, others["FF"], equal_var=False).pvalue
    p_lstm = ttest_ind(mine, others["LSTM"], equal_var=False).pvalue
    assert p_ff < 0.05 <= p_lstm  # so the sentence must name one of each
    assert "a lower one than LSTM" in text
    assert "Significant at the 5 % level: against FF" in text
    assert "Within the seed spread (p ≥ 0.05): against LSTM" in text
    assert "Every difference is significant" not in text


def _hits(k: int, n: int = 4) -> list[bool]:
    return [True] * k + [False] * (n - k)


def test_the_sweep_choice_skips_a_lambda_that_loses_interpolation_and_tests_like_a_hand_welch(tmp_path):
    from scipy.stats import t as student

    out = tmp_path / "results"
    for seed, (dnc, reg) in enumerate(zip((1, 2, 2), (2, 3, 2))):  # extrap successes of 4
        _write_run(out, "dnc", seed, _hits(4), _hits(dnc), 1.0, 1.0)
        _write_run(out, "dnc_reg", seed, _hits(4), _hits(reg), 1.0, 1.0)
    extrap = {0.1: (2, 2, 3), 1.0: (4, 4, 4), 10.0: (3, 4, 4), 100.0: (1, 1, 1), 1000.0: (0, 0, 1)}
    for lam, hits in extrap.items():
        for seed, k in enumerate(hits):
            interp = _hits(2) if (lam == 1.0 and seed == 1) else _hits(4)  # λ = 1 loses interp once
            _write_run(out, "dnc_reg", seed, interp, _hits(k), 1.0, 1.0, protocol="reg_sweep",
                       name=f"dnc_reg-l2={lam:.0e}", variant={"l2_lambda": lam, "l2_norm": "mean"})
    c = sweep_choice(load_runs(out), "reg_sweep", "dnc_reg", "dnc_reg")
    assert c["complete"] and c["eligible"] == [0.1, 10.0, 100.0, 1000.0]
    assert c["best"] == 10.0 and c["seeds"] == 3  # λ = 1 has the top mean but is not eligible
    # Welch by hand: (75, 100, 100) against the plain DNC's (25, 50, 50); equal variances
    # 208.33, so t = 50 / sqrt(2 · 208.33 / 3) and Welch–Satterthwaite gives df = 4
    var = ((75 - 275 / 3) ** 2 + 2 * (100 - 275 / 3) ** 2) / 2
    t_stat = 50 / (2 * var / 3) ** 0.5
    p = 2 * student.sf(t_stat, 4)
    vs = c["vs"]["λ = 0"]
    assert vs["diff"] == pytest.approx(50.0) and vs["p"] == pytest.approx(p, rel=1e-9)
    assert vs["p_adjusted"] == pytest.approx(4 * p, rel=1e-9)  # best of 4 eligible λ
    assert c["vs"]["fast dnc_reg"]["mean"] == pytest.approx(100 * 7 / 12)
    lines = "\n".join(_sweep_verdict(load_runs(out), "reg_sweep", "dnc_reg", "dnc_reg"))
    assert "λ = 10 has the highest mean extrapolation cul-de-sac success" in lines
    assert ("significant at the 5 % level after the correction" in lines) == (4 * p < 0.05)


def test_a_default_stands_unless_the_sweeps_best_beats_its_own_seeds_significantly(tmp_path):
    from scipy.stats import t as student

    out = tmp_path / "results"
    # extrap successes of 4 per seed; λ = 1 loses interpolation on seed 1
    extrap = {0.1: (2, 2, 3), 1.0: (4, 4, 4), 10.0: (3, 4, 4), 1000.0: (0, 0, 1)}
    for lam, hits in extrap.items():
        for seed, k in enumerate(hits):
            interp = _hits(2) if (lam == 1.0 and seed == 1) else _hits(4)
            _write_run(out, "dnc_reg", seed, interp, _hits(k), 1.0, 1.0, protocol="reg_sweep",
                       name=f"dnc_reg-l2={lam:.0e}", variant={"l2_lambda": lam, "l2_norm": "mean"})
    runs = load_runs(out)
    assert default_stands(sweep_choice(runs, "reg_sweep", "dnc_reg", default=10.0), 10.0)  # the best
    # Welch by hand, 3 eligible λ: every group of three seeds here has the variance 208.33
    var = ((75 - 275 / 3) ** 2 + 2 * (100 - 275 / 3) ** 2) / 2
    for default, diff, stands in ((0.1, 100 / 3, True), (1000.0, 250 / 3, False)):
        c = sweep_choice(runs, "reg_sweep", "dnc_reg", default=default)
        v = c["vs"][f"the default λ = {default:g}"]
        p = 2 * student.sf(diff / (2 * var / 3) ** 0.5, 4)
        assert v["diff"] == pytest.approx(diff) and v["p_adjusted"] == pytest.approx(3 * p, rel=1e-9)
        assert (3 * p < 0.05) == (not stands)  # 0.1: p_adj 0.19; 1000: p_adj 0.008
        assert default_stands(c, default) is stands
    # a default that loses interpolation on a seed never stands, however close its mean
    assert not default_stands(sweep_choice(runs, "reg_sweep", "dnc_reg", default=1.0), 1.0)
    assert "the default λ = 10" not in sweep_choice(runs, "reg_sweep", "dnc_reg", default=10.0)["vs"]


def test_the_front_doors_dnc_reg_default_is_the_committed_sweeps_choice():
    # recipes/config/dagger_dnc.yaml against results/reg_sweep: a default changed without the
    # evidence (or evidence that moved) fails here
    runs = load_runs(RECIPES.parent / "results", ("fast", "reg_sweep"))
    lam, norm = study.default_l2()
    c = sweep_choice(runs, "reg_sweep", "dnc_reg", "dnc_reg", default=lam)
    assert c["complete"] and norm == study.PAPER_L2_NORM
    assert default_stands(c, lam)  # the sweep's best, or no significantly better λ
    # the study that keeps every policy runs fast's dnc_reg at the front door's default
    assert all(r.overrides == ("model.arch=dnc_reg", f"env.seed={r.seed}", *study.FAST_PINS)
               for r in study.protocol_runs("fast") if r.arch == "dnc_reg")


# The training settings a run's policy.pt records (its whole config) and that the study's
# protocols fix. optim.decay did not exist when the study ran: a constant rate then.
_TRAINING_KEYS = (("env", "envs_per_worker"), ("env", "val_stride"), ("env", "val_maps"),
                  ("env", "max_steps"), ("env", "train_maps"), ("env", "seed"),
                  ("optim", "name"), ("optim", "lr"), ("optim", "max_grad_norm"),
                  ("optim", "decay"), ("collector", "window"), ("collector", "total_frames"),
                  ("collector", "num_workers"), ("model", "arch"), ("model", "hidden"),
                  ("loss", "l2_lambda"), ("loss", "l2_norm"), ("loss", "beta"),
                  ("logger", "validate_every"))


def test_every_committed_run_s_overrides_compose_the_settings_it_trained_with():
    # The front door's defaults move (64 envs per worker, every validation map, Adam 2e-3 with
    # a cosine decay) but the study's protocols must not: composing each run's planned
    # overrides today gives the config its committed policy.pt recorded, key by key.
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from memnav_rl.trainers import load_checkpoint

    results, checked = RECIPES.parent / "results", 0
    with initialize_config_dir(str(RECIPES / "config"), version_base="1.3"):
        for protocol in study.PROTOCOLS:
            for run in study.protocol_runs(protocol):
                path = run.dir(results) / study.POLICY_FILE
                if run.alias_of is not None or not path.is_file():
                    continue  # trained under its canonical key / before runs kept their policy
                saved = load_checkpoint(path)["config"]
                now = OmegaConf.to_container(compose("dagger_dnc", overrides=list(run.overrides)))
                for section, key in _TRAINING_KEYS:
                    assert now[section][key] == saved[section].get(key), (run.key, section, key)
                checked += 1
    assert checked >= 100  # 107 distinct policies are committed


def test_the_confirm_protocol_runs_the_default_on_seeds_the_sweep_never_used():
    confirm = study.protocol_runs("confirm")
    lam, norm = study.default_l2()
    assert {r.arch for r in confirm} == {"dnc_reg"} and len(confirm) == 5
    assert all(f"loss.l2_lambda={lam}" in r.overrides and f"loss.l2_norm={norm}" in r.overrides for r in confirm)
    sweep_seeds = {r.seed for r in study.protocol_runs("reg_sweep")}
    assert sweep_seeds.isdisjoint(r.seed for r in confirm)


def test_run_metrics_average_the_draws_like_a_hand_count(tmp_path):
    out = tmp_path / "results"
    _write_run(out, "ff", 0, [True, False, False, False], [False], 1.0, 1.0)
    (run,) = load_runs(out)
    m = run_metrics(run, "interp", "cul_de_sac")
    assert m["success"] == pytest.approx(25.0)
    assert m["class_acc"] == pytest.approx(100 * (1.0 + 3 * 0.5) / 4)
    assert m["astar"] == pytest.approx(1.0)  # the mean over successful episodes only
    both = run_metrics(run, "interp", None)
    assert both["success"] == pytest.approx(40.0)  # 2 of 5 per draw


def test_a_training_whose_logs_stop_moving_is_stopped_with_its_process_group(tmp_path):
    """A hung training (here: a sleeping child and grandchild) is stopped after the stall time."""
    import time

    import reproduce_paper

    script = ("import subprocess, sys, time; "
              "subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(120)']); time.sleep(120)")
    (tmp_path / "train.log").write_text("started\n")
    start = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-c", script], process_group=0)
    code = reproduce_paper._wait_or_stop_stalled(proc, tmp_path, stall_s=2.0)
    assert code != 0 and time.monotonic() - start < 60
    assert "no progress for 2 s: stopped" in (tmp_path / "train.log").read_text()
    # the grandchild went with its group (allow it a few seconds to be reaped)
    for _ in range(50):
        alive = subprocess.run(["pgrep", "-g", str(proc.pid)], capture_output=True, text=True)
        if not alive.stdout.strip():
            break
        time.sleep(0.1)
    assert alive.stdout.strip() == ""


def test_every_planned_command_line_reads_back_through_hydras_grammar(tmp_path):
    # The sweep's run names hold '=' and '+' ("dnc_reg-l2=1e+02"): unquoted, Hydra refused the
    # paths built from them and every reg_sweep / lstm_reg run failed at once. Each override
    # must parse to exactly the intended value, here under a folder with a quote in its name.
    import reproduce_paper
    from hydra.core.override_parser.overrides_parser import OverridesParser

    parser = OverridesParser.create()
    out = tmp_path / "it's results"
    runs = study.plan(study.PROTOCOLS)
    assert any("=" in run.name for run in runs)  # the case that failed
    for run in runs:
        run_dir = run.dir(out)
        (run_dir / "checkpoints").mkdir(parents=True)
        (run_dir / "checkpoints" / "last.pt").touch()
        cmd = reproduce_paper._train_command(run, run_dir)
        values = {o.key_or_group: o.value() for o in parser.parse_overrides(cmd[2:])}
        assert values["logger.log_dir"] == str(run_dir.parent)
        assert values["logger.exp_name"] == run_dir.name
        assert values["hydra.run.dir"] == str(run_dir / "hydra")
        assert values["resume"] == str(run_dir / "checkpoints" / "last.pt")


def test_the_reason_given_for_a_claim_depends_on_the_protocol():
    claim = {"claim": "The DNC overfits: about 55 % extrapolation success", "verdict": "not reproduced"}
    assert "Adam" in _reason(claim, "fast")  # fast departs from the paper there
    paper = _reason(claim, "paper")
    assert "Adam" not in paper and "paper's optimiser" in paper
    assert _reason({**claim, "verdict": "reproduced"}, "paper") == "–"
