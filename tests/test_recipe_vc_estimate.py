"""Tests of recipes/vc_estimate.py: Table II outputs agree with the library, PNGs are written."""

import csv
import importlib.util
from pathlib import Path

import pytest
import torch

from memnav_rl.evaluation.vc import collect_vc_dataset, estimate_vc
from memnav_rl.modules import make_policy
from memnav_rl.trainers.checkpoint import save_checkpoint

ROOT = Path(__file__).resolve().parents[1]


def _recipe():
    spec = importlib.util.spec_from_file_location("vc_recipe", ROOT / "recipes" / "vc_estimate.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_checkpoint_and_untrained_arch_write_table_csv_and_pictures(tmp_path):
    recipe = _recipe()
    torch.manual_seed(0)
    net = make_policy("lstm")
    ckpt = save_checkpoint(tmp_path / "lstm.pt", net, None, {"model": {"arch": "lstm"}}, {})
    out = tmp_path / "vc"
    args = [str(ckpt), "--arch", "ff", "--episodes", "4", "--seed", "2", "--out", str(out)]
    estimates = recipe.main(args)
    assert list(estimates) == ["lstm", "ff-untrained"]

    # The recipe's numbers are the library's on the same expert episodes.
    data = collect_vc_dataset(net.eval(), episodes=4, seed=2)
    direct = estimate_vc(data.features, data.actions)
    assert estimates["lstm"].radius == pytest.approx(direct.radius, rel=1e-9)
    with (out / "table2.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == 8 and {r["model"] for r in rows} == {"lstm", "ff-untrained"}
    for row in rows:
        if row["model"] == "lstm":
            assert float(row["eta_est"]) == pytest.approx(direct[row["class"]].eta, rel=1e-6)
            assert int(row["n_support"]) == direct[row["class"]].n_support
    markdown = (out / "table2.md").read_text()
    assert f"| lstm ({direct.radius:.2f}) | η_est |" in markdown
    assert "| ff (37.2) | η_est | 8,558.6 |" in markdown  # the paper's table beside ours
    for name in ("fig4_pca.png", "fig4_pca_lstm.png", "fig4_pca_ff-untrained.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_needs_a_model():
    recipe = _recipe()
    with pytest.raises(SystemExit):
        recipe.parse_args([])
    with pytest.raises(SystemExit):
        recipe.parse_args(["--arch", "gru"])
