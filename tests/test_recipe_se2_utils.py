"""recipes/se2_utils.py: the env=se2 builders of the DAgger recipe."""

import pytest
import se2_utils

from memnav_rl.envs import map_set


def test_policy_and_loss_follow_the_action_interface():
    prim = {"action": "primitives"}
    cont = {"action": "continuous", "v_max": 0.8, "w_max": 1.0}
    assert se2_utils.policy_kwargs(prim) == {"obs_dim": 146, "num_actions": 7}
    kw = se2_utils.policy_kwargs(cont)
    assert kw["action"] == "continuous" and kw["action_low"] == [0.0, -1.0]
    assert kw["action_high"] == [0.8, 1.0]
    assert se2_utils.loss_kwargs(prim, {}) == {"objective": "cross_entropy"}
    assert se2_utils.loss_kwargs(cont, {"continuous": "mse"}) == {"objective": "mse"}
    assert se2_utils.loss_kwargs(cont, {}) == {"objective": "gaussian_nll"}
    assert se2_utils.label_key(prim) == "expert_primitive"
    assert se2_utils.label_key(cont) == "expert_action"


def test_the_mixture_head_is_a_config_key_with_its_own_objective():
    from memnav_rl.modules import make_policy
    from memnav_rl.objectives import DAggerLoss

    mixture = {"action": "continuous", "continuous_head": "mixture", "components": 3}
    kw = se2_utils.policy_kwargs(mixture)
    assert kw["continuous_head"] == "mixture" and kw["components"] == 3
    assert kw["action_high"] == [1.0, 1.5707963267948966]
    policy = make_policy("ff", hidden=8, **kw)
    assert policy.config["components"] == 3 and policy.continuous_head == "mixture"
    assert se2_utils.policy_kwargs({**mixture, "components": None})["components"] == 5
    assert se2_utils.loss_kwargs(mixture, {}) == {"objective": "mixture_nll"}
    assert se2_utils.loss_kwargs(mixture, {"continuous": None}) == {"objective": "mixture_nll"}
    DAggerLoss(policy, **se2_utils.loss_kwargs(mixture, {}))
    # the Gaussian head stays the default, with the objectives it had
    assert "continuous_head" not in se2_utils.policy_kwargs({"action": "continuous"})
    assert se2_utils.loss_kwargs({"action": "continuous", "continuous_head": "gaussian"},
                                 {"continuous": None}) == {"objective": "gaussian_nll"}
    with pytest.raises(ValueError, match=r"env.continuous_head must be one of \('gaussian', 'mixture', 'anchored'\), got 'gmm'"):
        se2_utils.check_env({"continuous_head": "gmm"})
    with pytest.raises(ValueError, match=r"env.components must be an int >= 1, got 0"):
        se2_utils.check_env({"components": 0})
    with pytest.raises(ValueError, match=r"loss.continuous must be one of \('mixture_nll',\) or null "
                                         r"with env.continuous_head='mixture', got 'mse'"):
        se2_utils.loss_kwargs(mixture, {"continuous": "mse"})
    se2_utils.check_env({"action": "continuous", **mixture})


def test_the_anchored_head_is_anchored_at_the_env_s_own_primitives():
    import torch

    from memnav_rl.envs import MapSpec, SE2NavEnv
    from memnav_rl.modules import make_policy
    from memnav_rl.objectives import DAggerLoss

    anchored = {"action": "continuous", "continuous_head": "anchored", "v_max": 0.8}
    kw = se2_utils.policy_kwargs(anchored)
    env = SE2NavEnv([MapSpec("cul_de_sac", 2, 0)], batch_size=[1], v_max=0.8)
    # the env's float32 (v, omega) table, value for value: a mean on its anchor is the
    # primitive itself once the env reads the action back as float32
    assert torch.equal(torch.tensor(kw["anchors"], dtype=torch.float32), env.primitives)
    assert "components" not in kw
    policy = make_policy("lstm", hidden=8, **kw)
    assert policy.continuous_head == "anchored" and policy.config["anchors"] == kw["anchors"]
    assert se2_utils.loss_kwargs(anchored, {}) == {"objective": "anchored_nll"}
    assert se2_utils.loss_kwargs(anchored, {"continuous": "mixture_nll"}) == {
        "objective": "mixture_nll"}
    DAggerLoss(policy, **se2_utils.loss_kwargs(anchored, {}))
    with pytest.raises(ValueError, match=r"loss.continuous must be one of \('anchored_nll', "
                                         r"'mixture_nll'\) or null with env.continuous_head="
                                         r"'anchored', got 'gaussian_nll'"):
        se2_utils.loss_kwargs(anchored, {"continuous": "gaussian_nll"})


def test_maps_filter_by_kind_and_stride_and_the_env_uses_them():
    culs = se2_utils.maps_of("train", "cul_de_sac")
    assert culs == [m for m in map_set("train") if m.kind == "cul_de_sac"] and len(culs) == 40
    assert se2_utils.maps_of("train", None, 20) == map_set("train")[::20]
    env = se2_utils.make_env({"train_kind": "cul_de_sac", "envs_per_worker": 3, "v_max": 0.5})()
    assert env.base_env.v_max == 0.5 and env.batch_size == (3,)
    assert {m.kind for m in env.base_env.maps} == {"cul_de_sac"}
    assert sorted(se2_utils.env_kwargs({"dt": 0.25, "v_max": None, "seed": 3})) == ["dt"]


def test_bad_settings_name_the_key():
    with pytest.raises(ValueError, match=r"env.action must be one of .*'grid'"):
        se2_utils.action_of({"action": "grid"})
    with pytest.raises(ValueError, match="map kind must be one of"):
        se2_utils.maps_of("train", "u_turn")
    with pytest.raises(ValueError, match="eval kind 'u_turn' leaves no map of set 'interp'"):
        se2_utils.make_evaluator({"eval_kind": "u_turn"}, "interp")
    with pytest.raises(ValueError, match=r"loss.continuous must be one of \('gaussian_nll', 'mse'\), got 'l1'"):
        se2_utils.loss_kwargs({"action": "continuous"}, {"continuous": "l1"})
    with pytest.raises(ValueError, match=r"env.start_heading must be one of \('goal', 'random'\), got 'north'"):
        se2_utils.check_env({"start_heading": "north"})
    with pytest.raises(ValueError, match=r"env.v_max must be a finite number > 0 or null, got 0"):
        se2_utils.check_env({"v_max": 0})
    with pytest.raises(ValueError, match=r"env.expert must be one of \('pursuit', 'lattice'\), got 'astar'"):
        se2_utils.check_env({"expert": "astar"})


@pytest.mark.parametrize("expert", ["pursuit", "lattice"])
def test_env_expert_picks_the_teacher_whose_labels_the_workers_write(expert):
    import torch
    from torchrl.envs import TransformedEnv

    from memnav_rl.envs import SE2NavEnv
    from memnav_rl.experts import SE2Expert, SE2LatticeExpert

    cfg = {"train_kind": "cul_de_sac", "envs_per_worker": 3, "max_steps": 40}
    env = se2_utils.make_env({**cfg, "expert": expert} if expert == "lattice" else cfg)()
    teacher = {"pursuit": SE2Expert, "lattice": SE2LatticeExpert}[expert]
    assert type(env.transform) is teacher
    # the same labels as that expert on its own env, step for step under a fixed driver
    ref = TransformedEnv(SE2NavEnv(se2_utils.maps_of("train", "cul_de_sac"), batch_size=[3],
                                   max_steps=40, action="primitives"), teacher())
    for e in (env, ref):
        e.set_seed(5)
    a, b = env.reset(), ref.reset()
    actions = torch.randint(7, (12, 3), generator=torch.Generator().manual_seed(2))
    for t in range(12):
        assert torch.equal(a["expert_primitive"], b["expert_primitive"]), t
        a = env.step(a.set("action", actions[t]))["next"]
        b = ref.step(b.set("action", actions[t]))["next"]


def test_start_offsets_repeat_each_training_map_at_each_offset():
    import dataclasses

    import se2_utils

    base = se2_utils.training_maps({"train_kind": "cul_de_sac"})
    mixed = se2_utils.training_maps({"train_kind": "cul_de_sac", "start_offsets": [2, 4]})
    assert mixed == [dataclasses.replace(m, start_offset=o) for m in base for o in (2, 4)]
    assert {m.start_offset for m in base} == {3}
    env = se2_utils.make_env({"train_kind": "cul_de_sac", "start_offsets": [2, 4],
                              "envs_per_worker": 2, "max_steps": 50})()
    assert env.base_env.maps == mixed
    for bad in ([], [0], "3", [2, 1.5]):
        with pytest.raises(se2_utils.ConfigError, match="start_offsets"):
            se2_utils.check_env({"start_offsets": bad})
