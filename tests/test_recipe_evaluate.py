"""Tests of recipes/evaluate.py: outputs, the expert baseline, checkpoint errors."""

import csv
import importlib.util
from pathlib import Path

import pytest
import torch

from memnav_rl.modules import make_policy
from memnav_rl.trainers.checkpoint import save_checkpoint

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
