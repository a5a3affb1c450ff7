"""Tests of recipes/evaluate.py: outputs, the expert baseline, checkpoint errors."""

import csv
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from memnav_rl.evaluation import eval_set, evaluate
from memnav_rl.modules import make_policy
from memnav_rl.trainers.checkpoint import load_policy, save_checkpoint

ROOT = Path(__file__).resolve().parents[1]


def _recipe():
    spec = importlib.util.spec_from_file_location(
        "evaluate_recipe", ROOT / "recipes" / "evaluate.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_expert_baseline_and_checkpoint_write_every_output(tmp_path):
    recipe = _recipe()
    torch.manual_seed(0)
    ckpt = save_checkpoint(
        tmp_path / "ff.pt", make_policy("ff"), None, {"model": {"arch": "ff"}}, {"frames": 0}
    )
    out = tmp_path / "eval"
    results = recipe.main(
        [
            str(ckpt),
            "--expert",
            "--sets",
            "both",
            "--maps",
            "6",
            "--out",
            str(out),
            "--trajectories",
            "1",
            "--gif",
        ]
    )
    assert set(results) == {"interp", "extrap"}
    assert set(results["interp"]) == {"ff", "expert"}
    for name in (
        "episodes.csv",
        "results.csv",
        "results.md",
        "fig5_class_accuracy.png",
        "fig5_astar_ratio.png",
    ):
        assert (out / name).stat().st_size > 0, name
    with open(out / "episodes.csv") as fh:
        episodes = list(csv.DictReader(fh))
    assert len(episodes) == 2 * 2 * 6  # sets x policies x maps
    expert = [e for e in episodes if e["label"] == "expert"]
    assert all(e["success"] == "True" and float(e["class_accuracy"]) == 1.0 for e in expert)
    with open(out / "results.csv") as fh:
        rows = list(csv.DictReader(fh))
    ff_rows = [r for r in rows if r["label"] == "ff" and r["test_set"] == "extrap"]
    # The paper's published FF extrapolation numbers sit beside ours.
    assert {r["paper_success_pct"] for r in ff_rows} == {"75.5", "47.5"}
    md = (out / "results.md").read_text()
    assert "| FF | Parallel Walls |" in md and "(paper)" in md and "Table IV" in md
    pics = sorted((out / "trajectories").iterdir())
    assert any(p.suffix == ".png" for p in pics) and any(p.suffix == ".gif" for p in pics)
    assert all("cul_de_sac" in p.name for p in pics)


def test_incompatible_checkpoint_is_refused(tmp_path):
    recipe = _recipe()
    # Weights of an FF network under a config that says LSTM: the rebuilt network differs.
    bad = save_checkpoint(
        tmp_path / "bad.pt", make_policy("ff"), None, {"model": {"arch": "lstm"}}, {"frames": 0}
    )
    with pytest.raises(ValueError, match="does not match"):
        recipe.main([str(bad), "--sets", "interp", "--maps", "2", "--out", str(tmp_path / "o")])
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="checkpoint"):
        recipe.main([str(junk), "--out", str(tmp_path / "o")])


def test_needs_a_policy():
    with pytest.raises(SystemExit):
        _recipe().parse_args([])


def _ff_checkpoint(path: Path, seed: int) -> Path:
    torch.manual_seed(seed)
    return save_checkpoint(path, make_policy("ff"), None, {"model": {"arch": "ff"}}, {"frames": 0})


def test_checkpoints_of_one_arch_from_several_runs_are_labelled_by_run(tmp_path):
    recipe = _recipe()
    paths = [_ff_checkpoint(tmp_path / run / "checkpoints" / "best.pt", i)
             for i, run in enumerate(("run_a", "run_b", "run_c"))]
    out = tmp_path / "eval"
    results = recipe.main([*map(str, paths), "--sets", "interp", "--maps", "2", "--out", str(out),
                           "--trajectories", "0"])
    labels = ["ff:run_a/best", "ff:run_b/best", "ff:run_c/best"]
    assert list(results["interp"]) == labels
    with open(out / "episodes.csv") as fh:
        episodes = list(csv.DictReader(fh))
    assert sorted({e["label"] for e in episodes}) == labels
    assert len(episodes) == 3 * 2
    # each label carries its own run's results: the same as evaluating that file alone
    test = eval_set("interp", 0)
    for path, label in zip(paths, labels):
        alone = evaluate(load_policy(path)[0], test.maps[:2], test.max_steps, seed=0)
        assert results["interp"][label].episodes == alone.episodes, label
    # same run and file names in two folders: the paths tell them apart
    other = _ff_checkpoint(tmp_path / "elsewhere" / "run_a" / "checkpoints" / "best.pt", 7)
    assert recipe.checkpoint_labels([paths[0], other], ["ff", "ff"]) == [f"ff:{paths[0]}", f"ff:{other}"]


def test_the_same_checkpoint_twice_is_refused(tmp_path):
    recipe = _recipe()
    path = _ff_checkpoint(tmp_path / "run" / "checkpoints" / "best.pt", 0)
    with pytest.raises(ValueError, match=r"get the same label 'ff:.*best\.pt' \(the same file given twice\?\)"):
        recipe.main([str(path), str(path), "--sets", "interp", "--maps", "1", "--out",
                     str(tmp_path / "eval")])


def test_an_unwritable_out_is_refused_before_any_evaluation(tmp_path, monkeypatch):
    recipe = _recipe()
    blocker = tmp_path / "a_file"
    blocker.write_text("")

    def never(*args, **kwargs):
        raise AssertionError("evaluated before checking --out")

    monkeypatch.setattr(recipe, "evaluate", never)
    with pytest.raises(ValueError, match=r"--out '.*a_file/eval' is not a writable folder"):
        recipe.main(["--expert", "--sets", "interp", "--maps", "1", "--out", str(blocker / "eval")])
    done = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "evaluate.py"), "--expert", "--sets", "interp",
         "--maps", "1", "--out", str(blocker / "eval")],
        capture_output=True, text=True, timeout=300, check=False,
    )
    assert done.returncode == 2
    assert done.stderr.startswith("evaluate.py: error: --out") and done.stderr.count("\n") == 1


def test_the_tables_are_printed_before_any_file_is_written(tmp_path, monkeypatch, capsys):
    recipe = _recipe()

    def full_disk(rows, path):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(recipe, "write_rows_csv", full_disk)
    with pytest.raises(PermissionError):
        recipe.main(["--expert", "--sets", "interp", "--maps", "2", "--out", str(tmp_path / "e")])
    printed = capsys.readouterr().out
    assert "# Evaluation results" in printed and "| expert | Parallel Walls | 100.0" in printed
    assert not (tmp_path / "e" / "results.md").exists()


# ------------------------------------------------------------------ SE(2) checkpoints
SE2_ENV = ROOT / "recipes" / "config" / "env" / "se2.yaml"


def _se2_checkpoint(path: Path, arch: str, straight: bool = False, **env) -> Path:
    """A checkpoint as ``dagger_dnc.py env=se2`` writes one: the env's policy head, and the
    ``env=se2`` section (with ``env`` overrides) in its config. ``straight``: the readout
    zeroed and its bias on primitive 0, so that the policy drives straight ahead whatever it
    sees (through every pair of parallel walls, into the closed end of every cul-de-sac)."""
    import se2_utils
    import yaml

    env_cfg = {**yaml.safe_load(SE2_ENV.read_text()), **env}
    torch.manual_seed(0)
    policy = make_policy(arch, **se2_utils.policy_kwargs(env_cfg))
    if straight:
        readout = [m for m in policy.modules() if isinstance(m, torch.nn.Linear)][-1]
        with torch.no_grad():
            readout.weight.zero_()
            readout.bias.copy_(torch.eye(readout.out_features)[0])
    config = {"env": env_cfg, "model": dict(policy.config)}
    return save_checkpoint(path, policy, None, config, {"frames": 0})


@pytest.mark.parametrize("sets, maps", [("interp", 6), ("both", 2)])
def test_se2_checkpoints_are_scored_as_evaluate_se2_scores_them(tmp_path, capsys, sets, maps):
    from memnav_rl.evaluation import evaluate_se2, se2_eval_set

    recipe = _recipe()
    straight = _se2_checkpoint(tmp_path / "ff.pt", "ff", straight=True, dt=0.4)
    # an untrained LSTM turns until the step limit: the time-out column is not all zeros
    # (400 steps a map, so only on the interp maps; the extrap limit is 1500)
    ckpts = {"ff": (straight, {"dt": 0.4})}
    if sets == "interp":
        ckpts["lstm"] = (_se2_checkpoint(tmp_path / "lstm.pt", "lstm"), {})
    out = tmp_path / "eval"
    results = recipe.main([*(str(p) for p, _ in ckpts.values()), "--sets", sets, "--maps",
                           str(maps), "--out", str(out), "--trajectories", "0"])
    printed = capsys.readouterr().out
    names = ["interp", "extrap"] if sets == "both" else ["interp"]
    assert list(results) == names
    with open(out / "episodes.csv") as fh:
        episodes = list(csv.DictReader(fh))
    assert len(episodes) == len(names) * len(ckpts) * maps
    for name in names:
        test = se2_eval_set(name)
        for label, (path, env_kwargs) in ckpts.items():
            # the same maps and policy, scored by evaluate_se2 itself, with the env
            # settings spelled out here rather than read from the checkpoint's config
            alone = evaluate_se2(load_policy(path)[0], test.maps[:maps], test.max_steps,
                                 action="primitives", env_kwargs=env_kwargs)
            assert alone.to_markdown() in printed, (name, label)
            line = next(s for s in printed.splitlines() if s.strip().startswith(f"{label} {name}:"))
            for row in alone.table():
                assert (f"{row['kind']} success {100 * row['success']:.1f}% collision "
                        f"{100 * row['collision']:.1f}% time-out {100 * row['truncated']:.1f}%"
                        ) in line, (name, label, row["kind"])
            rows = [e for e in episodes if e["test_set"] == name and e["label"] == label]
            assert rows == [{"test_set": name, "label": label, "action": "primitives",
                             **{k: str(v) for k, v in e.items()}} for e in alone.episodes]
            if label == "ff":  # straight ahead, 0.4 s a step: known without any rollout
                assert [r["success"] == "True" for r in rows] == [
                    m.kind == "parallel_walls" for m in test.maps[:maps]]
                assert [r["collision"] == "True" for r in rows] == [
                    m.kind == "cul_de_sac" for m in test.maps[:maps]]
                assert all(float(r["time_to_goal"]) == pytest.approx(0.4 * int(r["steps"]))
                           for r in rows if r["success"] == "True")
            else:
                assert any(r["truncated"] == "True" for r in rows)
    with open(out / "results.csv") as fh:
        aggregates = list(csv.DictReader(fh))
    assert {(r["test_set"], r["label"]) for r in aggregates} == {
        (n, label) for n in names for label in ckpts}
    assert "# Evaluation results: the SE(2) robot" in (out / "results.md").read_text()
    assert not (out / "trajectories").exists()


def _recipe_that_never_evaluates(monkeypatch):
    """evaluate.py with both evaluation functions replaced by ones that fail the test."""
    recipe = _recipe()

    def never(*args, **kwargs):
        raise AssertionError("evaluated before refusing")

    monkeypatch.setattr(recipe, "evaluate_se2", never)
    monkeypatch.setattr(recipe, "evaluate", never)
    return recipe


@pytest.mark.parametrize("args, message", [
    (["--expert"], r"--expert is for grid checkpoints only, got it with the SE\(2\) checkpoint"),
    (["--gif"], r"--gif is for grid checkpoints only"),
    (["--trajectories", "1"], r"--trajectories 1 is for grid checkpoints only"),
    (["--device", "cuda"], r"--device cuda is for grid checkpoints only, .*runs on the CPU"),
])
def test_grid_only_options_are_refused_for_se2_before_any_evaluation(tmp_path, monkeypatch,
                                                                       args, message):
    recipe = _recipe_that_never_evaluates(monkeypatch)
    se2 = _se2_checkpoint(tmp_path / "se2.pt", "ff")
    with pytest.raises(ValueError, match=message):
        recipe.main([str(se2), *args, "--sets", "interp", "--maps", "1", "--out",
                     str(tmp_path / "eval")])


def test_grid_and_se2_checkpoints_together_and_a_bad_se2_config_are_refused(tmp_path,
                                                                            monkeypatch):
    recipe = _recipe_that_never_evaluates(monkeypatch)
    se2 = _se2_checkpoint(tmp_path / "se2.pt", "ff")
    grid = _ff_checkpoint(tmp_path / "grid.pt", 0)
    with pytest.raises(ValueError, match=r"'.*grid\.pt' \(env.name 'grid'\) and '.*se2\.pt' "
                                         r"\(env.name 'se2'\) are for different robots"):
        recipe.main([str(grid), str(se2), "--out", str(tmp_path / "eval")])
    policy, config = load_policy(se2)
    config["env"]["action"] = "wheels"
    bad = save_checkpoint(tmp_path / "bad.pt", policy, None, config, {"frames": 0})
    with pytest.raises(ValueError, match=r"checkpoint '.*bad\.pt': env.action must be one of "
                                         r"\('primitives', 'continuous'\), got 'wheels'"):
        recipe.main([str(bad), "--out", str(tmp_path / "eval")])
    config["env"]["name"] = "boat"
    boat = save_checkpoint(tmp_path / "boat.pt", policy, None, config, {"frames": 0})
    with pytest.raises(ValueError, match=r"'.*boat\.pt' has env.name 'boat'; evaluate.py "
                                         r"scores \('grid', 'se2'\)"):
        recipe.main([str(boat), "--out", str(tmp_path / "eval")])


def test_a_grid_only_option_with_an_se2_checkpoint_is_one_line_and_exit_code_2(tmp_path):
    se2 = _se2_checkpoint(tmp_path / "se2.pt", "ff")
    done = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "evaluate.py"), str(se2), "--gif", "--out",
         str(tmp_path / "eval")],
        capture_output=True, text=True, timeout=300, check=False,
    )
    assert done.returncode == 2, done.stderr[-2000:]
    assert done.stderr.splitlines() == [
        f"evaluate.py: error: --gif is for grid checkpoints only, got it with the SE(2) "
        f"checkpoint {str(se2)!r} (the trajectory pictures are drawn for grid episodes); "
        f"leave it out"
    ]
    assert not (tmp_path / "eval" / "episodes.csv").exists()
