"""The frame both expert transforms share (memnav_rl/experts/_expert_frame.py), checked on
AStarExpert and SE2Expert alike."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from memnav_rl.envs import GridNavEnv, MapSpec, SE2NavEnv
from memnav_rl.experts import AStarExpert, ExpertPolicy, SE2Expert, SE2ExpertPolicy
from memnav_rl.experts._expert_frame import _CopyLabel, _ExpertTransform

MAPS = [MapSpec("cul_de_sac", 3, 0), MapSpec("parallel_walls", 4, 90)]
PAIRS = [(AStarExpert, GridNavEnv, "a GridNavEnv"), (SE2Expert, SE2NavEnv, "an SE2NavEnv")]


@pytest.mark.parametrize(("cls", "env_cls", "env_name"), PAIRS)
def test_a_lone_tensordict_is_refused_naming_the_env(cls, env_cls, env_name):
    expert = cls()
    assert isinstance(expert, _ExpertTransform)
    with pytest.raises(RuntimeError, match=rf"^{cls.__name__} labels from the history .* "
                                           rf"append it to {env_name} with TransformedEnv"):
        expert(TensorDict({}, batch_size=[1]))


@pytest.mark.parametrize(("cls", "env_cls", "env_name"), PAIRS)
def test_an_unappended_expert_says_so(cls, env_cls, env_name):
    with pytest.raises(RuntimeError, match=rf"{cls.__name__} must be appended to an env"):
        cls()._base_env()


def test_the_base_env_must_offer_what_the_expert_reads():
    # the SE(2) expert on the grid env: the first attribute the grid env lacks is named
    grid = GridNavEnv(MAPS, batch_size=[1], seed=0)
    missing = next(a for a in SE2Expert._ENV_ATTRS if not hasattr(grid, a))
    assert missing == "v_max"
    with pytest.raises(TypeError, match=r"SE2Expert needs an SE2NavEnv-like base env with "
                                        r"'v_max', got GridNavEnv"):
        TransformedEnv(grid, SE2Expert()).reset()


@pytest.mark.parametrize(("cls", "env_cls", "env_name"), PAIRS)
def test_reset_and_step_label_only_the_masked_envs(cls, env_cls, env_name):
    env = TransformedEnv(env_cls(MAPS, batch_size=[2], sampling="cycle", seed=0), cls())
    td = env.reset()
    assert set(cls._OUT_KEYS) <= set(td.keys())
    policy = ExpertPolicy() if cls is AStarExpert else SE2ExpertPolicy()
    td = env.step(policy(td))["next"]
    labels = {k: td[k].clone() for k in cls._OUT_KEYS}
    # a step of env 1 only: env 0 keeps its label, whatever its input
    td = policy(td)
    td["_step"] = torch.tensor([False, True])
    out = env.step(td)["next"]
    for k in cls._OUT_KEYS:
        assert torch.equal(out[k][0], labels[k][0])


def test_copy_label_is_a_copy():
    label = torch.tensor([2, 0, 3])
    out = _CopyLabel()(label)
    assert torch.equal(out, label) and out.data_ptr() != label.data_ptr()
