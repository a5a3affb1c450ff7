"""The front-door recipe end to end on a tiny budget: trains, checkpoints, evaluates, prints."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

from memnav_rl.trainers import load_policy

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "dagger_dnc.py"


@pytest.mark.slow
def test_tiny_run_writes_checkpoints_and_prints_the_paper_table(tmp_path):
    cmd = [
        sys.executable,
        str(RECIPE),
        "model.arch=lstm",
        "collector.mode=single",
        "collector.total_frames=400",
        "env.envs_per_worker=8",
        "env.val_stride=20",
        "logger.validate_every=200",
        "logger.progress_bar=false",
        f"logger.log_dir={tmp_path}",
        "logger.exp_name=tiny",
        f"hydra.run.dir={tmp_path / 'hydra'}",
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr[-3000:]
    # The paper-style table: one row per map type with success, accuracy and A* ratio.
    rows = [
        line
        for line in out.stdout.splitlines()
        if re.match(r"\| (Parallel Walls|Cul-de-sac) \|", line)
    ]
    assert len(rows) == 2, out.stdout
    for row in rows:
        success = float(row.split("|")[3].split()[0])
        assert 0.0 <= success <= 100.0
    ckpt = tmp_path / "tiny" / "checkpoints"
    assert (ckpt / "best.pt").is_file() and (ckpt / "last.pt").is_file()
    policy, config = load_policy(ckpt / "last.pt")
    assert config["model"]["arch"] == policy.config["arch"] == "lstm"
    assert "400 frames" in out.stdout.replace(",", "")
