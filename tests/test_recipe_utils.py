"""recipes/utils.py: the grid env's builders, the L2 group and decoupled weight decay, and the
config checks of the DAgger recipe."""

from pathlib import Path

import pytest
import torch
import utils

from memnav_rl.modules import make_policy

RECIPES = Path(utils.__file__).parent


def test_l2_groups_name_the_memory_parameters():
    reg = make_policy("dnc_reg", hidden=16, memory_size=8, word_size=4)
    assert [id(p) for p in utils.l2_group(reg)] == [id(p) for p in reg.regularized_parameters()]
    lstm = make_policy("lstm", hidden=16)
    assert utils.l2_group(lstm) == []
    group = utils.l2_group(lstm, "lstm")
    assert sum(p.numel() for p in group) == 4 * 16 * (16 + 16 + 2)  # W_ih, W_hh, two biases
    with pytest.raises(ValueError, match="has no LSTM layer"):
        utils.l2_group(make_policy("ff", hidden=8), "lstm")
    with pytest.raises(ValueError, match="must be 'auto' or 'lstm', got 'all'"):
        utils.l2_group(lstm, "all")


def test_decoupled_weight_decay_shrinks_only_the_group():
    """With zero gradients Adam moves nothing, so one AdamW step is θ ← (1 − lr·λ)·θ on the
    group and leaves every other parameter where it was."""
    policy = make_policy("lstm", hidden=8)
    group = utils.l2_group(policy, "lstm")
    opt = utils.make_optimizer(policy, {"name": "adam", "lr": 0.01}, decay_params=group, weight_decay=0.5)
    before = {id(p): p.detach().clone() for p in policy.parameters()}
    for p in policy.parameters():
        p.grad = torch.zeros_like(p)
    opt.step()
    ids = {id(p) for p in group}
    for p in policy.parameters():
        expected = before[id(p)] * (1 - 0.01 * 0.5) if id(p) in ids else before[id(p)]
        torch.testing.assert_close(p.detach(), expected, atol=1e-7, rtol=0)
    with pytest.raises(ValueError, match=r"needs optim\.name=adam, got 'rmsprop'"):
        utils.make_optimizer(policy, {"name": "rmsprop"}, decay_params=group, weight_decay=0.1)


# ---------------------------------------------------------------- one interface per env
ENV_BUILDERS = ("check_env", "make_env", "policy_kwargs", "loss_kwargs", "label_key",
                "make_validator", "make_evaluator", "save_result")


def test_every_env_group_has_a_builder_module_with_the_same_signatures():
    import inspect

    import dagger_dnc

    groups = {p.stem for p in (RECIPES / "config" / "env").glob("*.yaml")}
    assert set(dagger_dnc.ENVS) == groups == {"grid", "se2"}
    for name in ENV_BUILDERS:
        grid, se2 = (inspect.signature(getattr(m, name)) for m in dagger_dnc.ENVS.values())
        # se2's evaluator takes two more keywords (sampled actions); the shared ones agree
        assert list(grid.parameters) == list(se2.parameters)[: len(grid.parameters)], name


def test_the_grid_builders_read_the_env_section():
    from memnav_rl.envs import map_set

    cfg = {"train_maps": "train", "envs_per_worker": 3, "max_steps": 7, "val_maps": "interp",
           "val_stride": 25, "val_max_steps": 9}

    def step_limit(env):  # the step-count spec's bound is the env's step limit
        return int(env.base_env.observation_spec["step_count"].space.high.max())

    env = utils.make_env(cfg)()
    assert env.batch_size == (3,) and step_limit(env) == 7
    assert env.base_env.maps == map_set("train")
    validator = utils.make_validator(cfg)
    val_env = validator.env_fn()
    assert val_env.base_env.maps == map_set("interp")[::25] and val_env.batch_size == (4,)
    assert validator.max_steps == 9 and step_limit(val_env) == 9
    assert utils.label_key(cfg) == "expert_action" and utils.policy_kwargs(cfg) == {}


def test_the_grid_evaluator_runs_the_chosen_kind_of_the_test_set(tmp_path):
    """The expert itself, evaluated on the interp cul-de-sacs: every episode of that kind
    and only that kind, each a success, written back as one CSV row per episode."""
    from memnav_rl.evaluation import EvalResult, eval_set
    from memnav_rl.experts import ExpertPolicy

    result = utils.make_evaluator({"eval_kind": "cul_de_sac"}, "interp")(ExpertPolicy(), label="expert")
    culs = [m for m in eval_set("interp").maps if m.kind == "cul_de_sac"]
    assert len(result) == len(culs) == 50
    assert {e["kind"] for e in result.episodes} == {"cul_de_sac"}
    assert all(e["success"] for e in result.episodes)
    path = utils.save_result(result, tmp_path / "eval_interp")
    assert path == tmp_path / "eval_interp.csv"
    back = EvalResult.from_csv(path, max_steps=200)
    assert [e["length"] for e in back.episodes] == [e["length"] for e in result.episodes]


def test_the_loss_fits_each_envs_label():
    grid, _, decay = utils.make_loss(make_policy("ff", hidden=8), {}, **utils.loss_kwargs({}, {}),
                                     label_key=utils.label_key({}))
    assert grid.tensor_keys.expert_action == "expert_action" and grid.objective == "cross_entropy"
    assert decay == 0.0
    import se2_utils

    cont = {"action": "continuous"}
    se2, _, _ = utils.make_loss(make_policy("ff", hidden=8, **se2_utils.policy_kwargs(cont)),
                                {"continuous": "mse"}, **se2_utils.loss_kwargs(cont, {"continuous": "mse"}),
                                label_key=se2_utils.label_key(cont))
    assert se2.objective == "mse" and se2.tensor_keys.expert_action == "expert_action"
    prim = utils.make_loss(make_policy("ff", hidden=8, **se2_utils.policy_kwargs({})), {},
                           **se2_utils.loss_kwargs({}, {}), label_key=se2_utils.label_key({}))[0]
    assert prim.tensor_keys.expert_action == "expert_primitive"


# ---------------------------------------------------------------- config checks
def _compose(*overrides):
    from hydra import compose, initialize_config_dir

    with initialize_config_dir(str(RECIPES / "config"), version_base="1.3"):
        return compose("dagger_dnc", overrides=list(overrides))


def _check(cfg):
    import dagger_dnc

    utils.check_config(cfg)
    dagger_dnc.ENVS[cfg.env.name].check_env(cfg.env)


@pytest.mark.parametrize("overrides", [
    (),
    ("preset=paper",),
    ("env=se2",),
    ("env=se2", "env.action=continuous", "loss.continuous=mse", "env.train_kind=cul_de_sac"),
    ("env=se2", "env.action=continuous", "env.continuous_head=mixture", "env.components=3"),
    # the overrides the study's runs pass
    ("model.arch=lstm", "env.seed=3", "loss.l2_lambda=0.1", "loss.l2_norm=sum", "logger.log_dir=x",
     "logger.exp_name=y", "logger.progress_bar=false", "eval.enabled=false", "+resume=last.pt",
     "collector.total_frames=1000", "logger.validate_every=500", "loss.l2_lambda=null"),
    ("loss.l2_norm=decoupled", "optim.name=adam", "optim.max_grad_norm=null", "logger.backend="),
    ("target.success=0.95", "target.key=success_cul_de_sac"),
    ("optim.decay=cosine", "optim.decay_end=0.1"),
])
def test_the_shipped_configs_and_the_studys_overrides_pass_the_checks(overrides):
    _check(_compose(*overrides))


@pytest.mark.parametrize("override, message", [
    ("env.seed=abc", "env.seed must be an int >= 0, got 'abc'"),
    ("env.seed=true", "env.seed must be an int >= 0, got True"),
    ("env.seed=-1", "env.seed must be an int >= 0, got -1"),
    ("model.arch=foo", "model.arch must be one of ('ff', 'lstm', 'dnc', 'dnc_reg', 'gru', "
                       "'transformer', 'lru'), got 'foo'"),
    ("collector.mode=parallel", "collector.mode must be one of ('async', 'sync', 'single'), got 'parallel'"),
    ("collector.total_frames=0", "collector.total_frames must be an int >= 1, got 0"),
    ("env.envs_per_worker=2.5", "env.envs_per_worker must be an int >= 1, got 2.5"),
    ("env.val_maps=test", "env.val_maps must be one of ('train', 'interp', 'extrap'), got 'test'"),
    ("env.eval_kind=u_turn", "env.eval_kind must be one of ('cul_de_sac', 'parallel_walls', None), got 'u_turn'"),
    ("optim.name=sgd", "optim.name must be one of ('rmsprop', 'adam'), got 'sgd'"),
    ("optim.lr=0", "optim.lr must be a finite number > 0, got 0"),
    ("optim.decay=step", "optim.decay must be one of (None, 'cosine', 'linear'), got 'step'"),
    ("optim.decay_end=2", "optim.decay_end must be a fraction of optim.lr in [0, 1], got 2"),
    ("loss.l2_lambda=-0.1", "loss.l2_lambda must be a finite number >= 0 or null, got -0.1"),
    ("loss.l2_group=all", "loss.l2_group must be one of ('auto', 'lstm'), got 'all'"),
    ("loss.reduction=mean", "loss.reduction must be one of ('window', 'step'), got 'mean'"),
    ("loss.beta.start=2", "loss.beta.start must be a number in [0, 1], got 2"),
    ("loss.noise=2", "loss.noise must be a number in [0, 1], {start, end, frames} (or null: no "
                     "noise), got 2"),
    ("loss.noise_on=policy", "loss.noise_on must be one of ('all', 'expert'), got 'policy'"),
    ("logger.backend=mlflow", "logger.backend must be one of ('csv', 'tensorboard', 'wandb', ''), got 'mlflow'"),
    ("logger.progress_bar=maybe", "logger.progress_bar must be one of (True, False), got 'maybe'"),
    ("eval.set=test", "eval.set must be one of ('interp', 'extrap'), got 'test'"),
    ("target.success=1.5", "target.success must be a number in (0, 1] or null, got 1.5"),
    ("target.success=0", "target.success must be a finite number > 0 or null, got 0"),
    ("target.key=reward", "target.key must be one of ('success', 'success_cul_de_sac', "
                          "'success_parallel_walls'), got 'reward'"),
])
def test_a_bad_value_names_its_key_the_value_and_the_accepted_ones(override, message):
    with pytest.raises(utils.ConfigError) as err:
        _check(_compose(override))
    assert str(err.value) == message
    assert err.value.key == override.split("=")[0]


def test_a_noise_schedule_is_checked_as_beta_s_and_built_as_a_linear_one():
    with pytest.raises(utils.ConfigError) as err:
        _check(_compose("loss.noise={start:1.5,end:0,frames:10}"))
    assert str(err.value) == "loss.noise.start must be a number in [0, 1], got 1.5"
    assert err.value.key == "loss.noise.start"
    noise = utils.make_schedule(_compose("loss.noise={start:0.1,end:0,frames:300000}").loss.noise)
    assert (noise(0), noise(150_000), noise(300_000), noise(600_000)) == (
        pytest.approx(0.1), pytest.approx(0.05), 0.0, 0.0)
    assert utils.make_schedule(_compose().loss.noise) == 0.0  # the default: no noise


def test_process_start_is_before_this_test_and_after_the_machine_booted():
    # the interpreter running this test started before the call, and not a day ago
    now = __import__("time").perf_counter()
    start = utils.process_start()
    assert start <= now
    assert now - start < 86400.0
    if Path("/proc/self/stat").is_file():  # Linux: the kernel's start time, imports included
        assert now - start > 0.1


def test_the_lr_schedule_of_the_config():
    # the default: a cosine decay over the budget, to 0; the paper preset: constant
    default = utils.make_lr_schedule(_compose().optim, 300_000)
    assert (default.frames_to_end, default.shape, default(150_000), default(300_000)) == (
        300_000, "cosine", pytest.approx(0.5), pytest.approx(0.0))
    assert utils.make_lr_schedule(_compose("preset=paper").optim, 300_000) is None
    decay = utils.make_lr_schedule(_compose("optim.decay=linear", "optim.decay_end=0.25").optim, 1000)
    assert (decay.frames_to_end, decay.shape, decay(500), decay(1000)) == (1000, "linear", 0.625, 0.25)
