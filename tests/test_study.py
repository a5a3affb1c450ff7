"""recipes/study/protocols.py and the run bookkeeping of reproduce_paper.py: aliases, the policy each
run keeps, runs from before policies were kept, and measures.csv recomputed from policy.pt."""

import csv
import json
import math
from pathlib import Path

import pytest
import reproduce_paper
import study

from memnav_rl.modules import make_policy
from memnav_rl.trainers import load_policy
from memnav_rl.trainers.checkpoint import save_checkpoint


def test_the_pooled_study_has_over_100_distinct_trainings_and_aliases_point_at_equal_settings():
    runs = study.plan(study.PROTOCOLS)
    trained = [r for r in runs if r.alias_of is None]
    assert len(trained) >= 100 and len({r.key for r in trained}) == len(trained)
    assert len([r for r in trained if r.protocol == "fast"]) == 50
    assert {r.arch for r in trained if r.protocol == "fast"} == {"ff", "lstm", "dnc", "dnc_reg", "gru"}
    assert {r.seed for r in trained if r.protocol == "paper"} == set(range(5))
    lam, norm = study.default_l2()
    for alias in (r for r in runs if r.alias_of is not None):
        canonical = study.run_by_key(alias.alias_of)
        assert canonical.alias_of is None and canonical.protocol == "fast"
        assert (canonical.arch, canonical.seed) == (alias.arch, alias.seed)
        extra = set(alias.overrides) - set(canonical.overrides)
        # the alias only spells out what is the front door's default anyway
        assert extra <= {f"loss.l2_lambda={lam}", f"loss.l2_norm={norm}"}
        assert runs.index(canonical) < runs.index(alias)  # trained before it is linked
    assert study.plan(["confirm"])[0].key == "fast/dnc_reg/seed3"  # the canonical joins the plan


def _finished(out: Path, run: study.Run, with_policy: bool, arch: str = "ff") -> Path:
    run_dir = run.dir(out)
    run_dir.mkdir(parents=True)
    (run_dir / "run.json").write_text(json.dumps({"state": "done", "name": run.name, "arch": arch, "seed": run.seed}))
    (run_dir / "episodes.csv").write_text("x\n")
    if with_policy:
        save_checkpoint(run_dir / study.POLICY_FILE, make_policy(arch), None, {"model": {"arch": arch}}, {"frames": 0})
    return run_dir


def test_a_run_is_done_only_with_its_policy_and_a_legacy_folder_is_cleared(tmp_path):
    run = study.run_by_key("fast/ff/seed0")
    run_dir = _finished(tmp_path, run, with_policy=False)
    assert not study.is_done(run, tmp_path)
    assert run in reproduce_paper.cmd_plan(reproduce_paper.parse_args(
        ["plan", "--protocols", "fast", "--archs", "ff", "--seeds", "0", "--out", str(tmp_path)]))
    (run_dir / "logs").mkdir()
    reproduce_paper._clear_legacy(run_dir)
    assert list(run_dir.iterdir()) == []
    done = _finished(tmp_path, study.run_by_key("fast/ff/seed1"), with_policy=True)
    assert study.is_done(study.run_by_key("fast/ff/seed1"), tmp_path) and done.is_dir()


def test_an_alias_becomes_a_relative_link_to_its_trained_run(tmp_path):
    alias = study.run_by_key("confirm/" + study.protocol_runs("confirm")[0].name + "/seed3")
    with pytest.raises(RuntimeError, match="not done yet"):
        reproduce_paper._link_alias(alias, tmp_path)
    target = _finished(tmp_path, study.run_by_key("fast/dnc_reg/seed3"), with_policy=True, arch="ff")
    legacy = alias.dir(tmp_path)
    legacy.mkdir(parents=True)
    (legacy / "episodes.csv").write_text("old\n")  # its own training from before
    status = reproduce_paper._link_alias(alias, tmp_path)
    link = alias.dir(tmp_path)
    assert link.is_symlink() and not Path(link.readlink()).is_absolute()
    assert link.resolve() == target.resolve() and status["state"] == "done"
    assert study.is_done(alias, tmp_path)


def test_keep_policy_writes_weights_and_config_once(tmp_path):
    run = study.run_by_key("fast/lstm/seed2")
    run_dir = run.dir(tmp_path)
    net = make_policy("lstm")
    save_checkpoint(run_dir / "checkpoints" / "best.pt", net, None,
                    {"model": {"arch": "lstm"}, "optim": {"lr": 1e-3}}, {"frames": 100, "updates": 3})
    path = reproduce_paper._keep_policy(run, run_dir)
    policy, config = load_policy(path)
    assert config["study"]["run"] == run.key and config["optim"] == {"lr": 1e-3}
    for (k, a), b in zip(net.state_dict().items(), policy.state_dict().values()):
        assert a.dtype == b.dtype and bool((a == b).all()), k
    before = path.stat().st_mtime_ns
    reproduce_paper._keep_policy(run, run_dir)  # written once: never rewritten
    assert path.stat().st_mtime_ns == before


def test_measure_recomputes_a_runs_rows_from_its_policy(tmp_path):
    run = study.run_by_key("fast/ff/seed4")
    run_dir = _finished(tmp_path, run, with_policy=True)
    first = reproduce_paper.measure_run(run_dir, episodes=8)
    rows_a = {r["measure"]: r["value"] for r in csv.DictReader(open(first))}
    reproduce_paper.measure_run(run_dir, episodes=8)
    rows_b = {r["measure"]: r["value"] for r in csv.DictReader(open(first))}
    assert rows_a.keys() == rows_b.keys() and {"eta_est", "sharpness", "train_cds_success"} <= rows_a.keys()
    for k, v in rows_a.items():
        if k == "eta_hard":  # the hard-margin solver is iterated to a tolerance
            assert float(v) == pytest.approx(float(rows_b[k]), rel=1e-6, nan_ok=True)
        else:
            assert v == rows_b[k], k  # the same text
    # the paper's η_est as the run's own Table II computes it (C = 1 on the features)
    assert math.isfinite(float(rows_a["eta_est"])) and float(rows_a["radius"]) > 0
