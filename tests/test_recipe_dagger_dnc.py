"""The front-door recipe end to end on a tiny budget: trains, checkpoints, evaluates, prints;
and what it says when a config value is wrong."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from memnav_rl.trainers import load_checkpoint, load_policy

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "dagger_dnc.py"
NESTED_WARNING = "Nested TransformedEnvs"


def _refused(tmp_path, *overrides, **env):
    cmd = [sys.executable, str(RECIPE), *overrides, f"logger.log_dir={tmp_path / 'runs'}",
           f"hydra.run.dir={tmp_path / 'hydra'}"]
    environ = {k: v for k, v in os.environ.items() if k != "HYDRA_FULL_ERROR"}
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False,
                          env={**environ, **env})


@pytest.mark.parametrize("override, message", [
    ("env.seed=abc", "env.seed must be an int >= 0, got 'abc'"),
    ("model.arch=foo", "model.arch must be one of ('ff', 'lstm', 'dnc', 'dnc_reg', 'gru', "
                       "'transformer', 'lru'), got 'foo'"),
])
def test_a_bad_config_value_is_one_line_naming_the_key_and_exit_code_2(tmp_path, override, message):
    out = _refused(tmp_path, override)
    assert out.returncode == 2, out.stderr[-3000:]
    assert out.stderr.splitlines() == [f"dagger_dnc.py: error: {message}"]
    assert not (tmp_path / "runs").exists()  # refused before any work: no run folder


@pytest.mark.parametrize("overrides, message", [
    (["env.continuous_head=gmm"], "env.continuous_head must be one of ('gaussian', 'mixture', 'anchored'), got 'gmm'"),
    (["env.components=0"], "env.components must be an int >= 1, got 0"),
    (["env.continuous_head=mixture", "loss.continuous=mse"],
     "loss.continuous must be one of ('mixture_nll',) or null with env.continuous_head='mixture', "
     "got 'mse'"),
])
def test_a_bad_se2_head_value_is_one_line_and_exit_code_2(tmp_path, overrides, message):
    out = _refused(tmp_path, "env=se2", "env.action=continuous", *overrides)
    assert out.returncode == 2, out.stderr[-3000:]
    assert out.stderr.splitlines() == [f"dagger_dnc.py: error: {message}"]
    assert not (tmp_path / "runs").exists()


def test_settings_that_clash_are_one_line_too(tmp_path):
    # dnc_reg has an L2 group; decoupled weight decay on it needs Adam
    out = _refused(tmp_path, "optim.name=rmsprop", "loss.l2_norm=decoupled")
    assert out.returncode == 2, out.stderr[-3000:]
    assert out.stderr.splitlines() == [
        "dagger_dnc.py: error: decoupled weight decay (loss.l2_norm=decoupled) needs "
        "optim.name=adam, got 'rmsprop'"
    ]
    assert not (tmp_path / "runs" / "dagger_dnc_reg" / "checkpoints" / "last.pt").exists()


def test_hydra_full_error_shows_the_traceback_of_a_bad_value(tmp_path):
    out = _refused(tmp_path, "env.seed=abc", HYDRA_FULL_ERROR="1")
    assert out.returncode == 1
    assert "Traceback (most recent call last)" in out.stderr
    assert out.stderr.strip().splitlines()[-1] == "utils.ConfigError: env.seed must be an int >= 0, got 'abc'"


def test_the_validator_wraps_the_expert_env_without_torchrls_nested_env_warning(monkeypatch):
    """The validator appends the policy's primer to the expert's TransformedEnv; TorchRL warns
    once per process when it unwraps such a nesting by default, so the flag is reset here."""
    import warnings

    import torchrl.envs.transforms._base as transforms_base
    import utils

    from memnav_rl.modules import make_policy

    monkeypatch.setattr(transforms_base, "_AUTO_UNWRAP_WARNING_EMITTED", False)
    validator = utils.make_validator({"val_stride": 40, "val_max_steps": 5})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        result = validator(make_policy("lstm", hidden=8))
    assert result["episodes"] == 2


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
        "target.success=1.0",
        "target.key=success_cul_de_sac",
        f"logger.log_dir={tmp_path}",
        "logger.exp_name=tiny",
        f"hydra.run.dir={tmp_path / 'hydra'}",
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr[-3000:]
    assert NESTED_WARNING not in out.stderr
    assert (tmp_path / "tiny" / "eval_interp.csv").is_file()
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
    # the target was checked at each validation, each logged with its time since start-up
    val = tmp_path / "tiny" / "logs" / "scalars" / "val"
    success = [float(line.split(",")[1]) for line in (val / "success_cul_de_sac.csv").read_text().split()]
    assert len(success) == 2 and max(success) < 1.0  # validations at 200 and 400 frames
    assert "target:      success_cul_de_sac >= 1 not reached in 400 frames" in out.stdout.replace(",", "")
    wall = [float(line.split(",")[1]) for line in (val / "wall_s.csv").read_text().split()]
    assert 0.0 < wall[0] < wall[1]


@pytest.mark.slow
def test_the_l2_settings_reach_the_loss_and_the_optimizer(tmp_path):
    def run(name, *overrides):
        cmd = [
            sys.executable, str(RECIPE), "collector.mode=single", "collector.total_frames=40",
            "env.envs_per_worker=4", "env.val_stride=40", "logger.progress_bar=false",
            "logger.backend=", f"logger.log_dir={tmp_path}", f"logger.exp_name={name}",
            "eval.enabled=false", f"hydra.run.dir={tmp_path / ('hydra_' + name)}", *overrides,
        ]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)
        assert out.returncode == 0, out.stderr[-3000:]
        return load_checkpoint(tmp_path / name / "checkpoints" / "last.pt")

    decoupled = run("decoupled", "model.arch=dnc_reg", "loss.l2_norm=decoupled", "loss.l2_lambda=0.01")
    assert decoupled["optimizer_class"] == "AdamW"
    decays = sorted(g["weight_decay"] for g in decoupled["optimizer"]["param_groups"])
    assert decays == [0.0, 0.01]
    lstm = run("lstm", "model.arch=lstm", "loss.l2_group=lstm", "loss.l2_lambda=0.1")
    assert lstm["optimizer_class"] == "Adam"
    assert lstm["config"]["loss"]["l2_group"] == "lstm"


@pytest.mark.slow
@pytest.mark.parametrize("action, head", [("primitives", None), ("continuous", None),
                                          ("continuous", "anchored")])
def test_tiny_se2_run_trains_evaluates_and_writes_the_se2_table(tmp_path, action, head):
    import json

    cmd = [
        sys.executable, str(RECIPE), "env=se2", f"env.action={action}", "model.arch=lstm",
        *([f"env.continuous_head={head}", "env.expert=lattice"] if head else []),
        "collector.mode=single", "collector.total_frames=400", "env.envs_per_worker=8",
        "env.val_stride=20", "env.eval_kind=cul_de_sac", "logger.validate_every=200",
        "logger.progress_bar=false", f"logger.log_dir={tmp_path}", "logger.exp_name=se2",
        f"hydra.run.dir={tmp_path / 'hydra'}",
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr[-3000:]
    assert NESTED_WARNING not in out.stderr
    rows = [line for line in out.stdout.splitlines() if re.match(r"\| (Cul-de-sac|All) \|", line)]
    assert len(rows) == 2, out.stdout  # eval_kind=cul_de_sac: the 50 interp cul-de-sacs
    assert rows[0].split("|")[2].strip() == "50"
    data = json.loads((tmp_path / "se2" / "eval_interp.json").read_text())
    assert data["action"] == action and len(data["episodes"]) == 50
    assert {e["kind"] for e in data["episodes"]} == {"cul_de_sac"}
    policy, config = load_policy(tmp_path / "se2" / "checkpoints" / "best.pt")
    assert config["env"]["name"] == "se2" and policy.config["obs_dim"] == 146
    if action == "continuous":
        assert policy.config["action"] == "continuous" and policy.config["num_actions"] == 2
        assert policy.config["action_high"] == pytest.approx([1.0, 1.5707963])
        assert policy.continuous_head == (head or "gaussian")
        if head == "anchored":
            # trained by anchored_nll on the lattice expert's (v, omega), which are the
            # env's primitives bit for bit: the residuals got no gradient, so every
            # component's mean is still its primitive exactly, whatever the observation
            from memnav_rl.envs import MapSpec, SE2NavEnv

            primitives = SE2NavEnv([MapSpec("cul_de_sac", 2, 0)], action="primitives").primitives
            td = TensorDict({"observation": torch.randn(32, 146),
                             "is_init": torch.ones(32, 1, dtype=torch.bool)}, [32])
            with torch.no_grad():
                loc = policy(td)["loc"]
            assert torch.equal(loc, primitives.expand(32, 7, 2)), (loc - primitives).abs().amax()
    else:
        assert "action" not in policy.config and policy.config["num_actions"] == 7
