"""Tests of recipes/vc_estimate.py: Table II outputs agree with the library, PNGs are written."""

import csv
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from memnav_rl.evaluation.generalization.vc import collect_vc_dataset, estimate_vc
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
        recipe.parse_args(["--arch", "no_such_arch"])  # (gru is an arch now)


def _run(args, tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, str(ROOT / "recipes" / "vc_estimate.py"), *args]
    return subprocess.run(
        cmd, capture_output=True, text=True, timeout=300, check=False, cwd=tmp_path, env=env
    )


@pytest.mark.parametrize(
    ("make_args", "message"),
    [
        (lambda p: [str(p / "absent.pt")], "does not exist"),
        (lambda p: [str(p / "corrupt.pt")], "corrupt.pt"),
        (lambda p: ["--arch", "ff", "--episodes", "0"], "--episodes must be an integer >= 1"),
        (lambda p: ["--arch", "ff", "--C", "-1"], "--C must be a finite number > 0"),
    ],
    ids=["missing-checkpoint", "corrupt-checkpoint", "episodes-0", "negative-C"],
)
def test_bad_input_gives_one_line_and_exit_2(tmp_path, make_args, message):
    # Before: raw tracebacks and exit 1; recipes/evaluate.py prints one line and exits 2.
    (tmp_path / "corrupt.pt").write_bytes(b"PK\x03\x04 not a checkpoint at all")
    result = _run([*make_args(tmp_path), "--out", str(tmp_path / "vc")], tmp_path)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vc_estimate.py: error: "), result.stderr
    assert message in lines[0]
    assert "Traceback" not in result.stderr


def test_the_table_is_printed_before_a_failing_write(tmp_path, capsys):
    # The output folder passes the up-front check, but table2.md cannot be written (a folder
    # of that name): the estimate that took minutes must already be on the screen.
    recipe = _recipe()
    out = tmp_path / "vc"
    (out / "table2.md").mkdir(parents=True)
    with pytest.raises(IsADirectoryError):
        recipe.main(["--arch", "ff", "--episodes", "4", "--seed", "2", "--out", str(out), "--no-plots"])
    printed = capsys.readouterr().out
    assert "## Ours" in printed and "| ff-untrained (" in printed
