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
