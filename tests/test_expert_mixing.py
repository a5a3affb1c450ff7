"""memnav_rl.trainers.expert_mixing: the beta schedule by hand and the mixed acting policy."""

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from memnav_rl.trainers import ExpertMixing, LinearBeta


def _constant_policy(action: int):
    return TensorDictModule(
        lambda x: torch.full((x.shape[0],), action, dtype=torch.long), ["observation"], ["action"]
    )


def _next_draw_after(mix, batch, seed):
    """The global generator's next draw after ``mix`` acted once on ``batch`` envs from
    ``seed``: what the mixing consumed shows in it."""
    td = TensorDict({"observation": torch.zeros(batch, 3),
                     "expert_action": torch.ones(batch, dtype=torch.long)}, [batch])
    torch.manual_seed(seed)
    mix(td)
    return torch.rand(1)


def test_linear_beta_is_the_straight_line_then_flat_and_round_trips_its_repr():
    beta = LinearBeta(0.1, 0.9, 8)  # rising, too: the schedule is any line in [0, 1]
    assert [beta(f) for f in (0, 2, 4, 8, 80)] == pytest.approx([0.1, 0.3, 0.5, 0.9, 0.9])
    again = eval(repr(beta))  # our own repr: LinearBeta(start=..., ...)
    assert (again.start, again.end, again.frames_to_end) == (0.1, 0.9, 8)
    with pytest.raises(TypeError, match="start must be a float in"):
        LinearBeta(True, 0.0, 1)
    with pytest.raises(ValueError, match="frames must be >= 0, got -1"):
        beta(-1)


def test_beta_zero_leaves_the_policy_action_and_stamps_the_version():
    mix = ExpertMixing(_constant_policy(2), beta=0.0)
    mix.version.fill_(7)
    td = TensorDict({"observation": torch.zeros(5, 3), "expert_action": torch.zeros(5, dtype=torch.long)}, [5])
    out = mix(td)
    assert out["action"].tolist() == [2] * 5
    assert not out["expert_acted"].any()
    assert out["policy_version"].tolist() == [7] * 5
    # beta and version travel with the weights; the expert's key is read
    assert {"beta", "version"} <= set(mix.state_dict())
    assert "expert_action" in mix.in_keys
    assert mix.out_keys[-2:] == ["policy_version", "expert_acted"]


def test_the_expert_acts_exactly_where_the_draw_falls_below_beta():
    mix = ExpertMixing(_constant_policy(0), beta=0.3)
    td = TensorDict({"observation": torch.zeros(64, 3), "expert_action": torch.full((64,), 1)}, [64])
    torch.manual_seed(5)
    out = mix(td)
    torch.manual_seed(5)
    take = torch.rand(64) < 0.3  # the same draw, one per env
    assert torch.equal(out["expert_acted"], take)
    assert torch.equal(out["action"], take.long())


def test_a_beta_outside_zero_one_is_refused_with_the_value():
    with pytest.raises(ValueError, match=r"returned 1.5 at frames=0; expected \[0, 1\]"):
        ExpertMixing(_constant_policy(0), beta=1.5)
    with pytest.raises(TypeError, match="returned nan"):
        ExpertMixing(_constant_policy(0), beta=float("nan"))


def test_the_defaults_are_the_documented_ones():
    """``LinearBeta()`` runs from the expert alone (1.0) to the policy alone (0.0) within
    one frame; ``ExpertMixing(policy)`` is the paper's beta = 0 (the expert never acts)."""
    beta = LinearBeta()
    assert (beta.start, beta.end, beta.frames_to_end) == (1.0, 0.0, 1)
    assert [beta(0), beta(1), beta(9)] == [1.0, 0.0, 0.0]
    mix = ExpertMixing(_constant_policy(2))
    assert float(mix.beta) == 0.0
    td = TensorDict({"observation": torch.zeros(4, 3), "expert_action": torch.ones(4, dtype=torch.long)}, [4])
    assert mix(td)["action"].tolist() == [2] * 4


def test_one_frame_is_the_shortest_schedule_and_each_bound_is_named():
    assert LinearBeta(0.0, 0.0, 1)(0) == 0.0  # the paper's schedule is accepted
    with pytest.raises(ValueError, match="frames_to_end must be >= 1, got 0"):
        LinearBeta(1.0, 0.0, 0)
    with pytest.raises(ValueError, match=r"end must lie in \[0, 1\], got 1.5"):
        LinearBeta(0.0, 1.5, 1)
    with pytest.raises(TypeError, match="end must be a float in"):
        LinearBeta(0.0, "0.5", 1)


def test_a_bool_or_a_string_beta_is_refused_as_a_type():
    with pytest.raises(TypeError, match="the beta schedule returned True at frames=0"):
        ExpertMixing(_constant_policy(0), beta=True)
    with pytest.raises(TypeError, match=r"the beta schedule returned '0\.5' at frames=0"):
        ExpertMixing(_constant_policy(0), beta="0.5")


def test_beta_zero_draws_no_random_number():
    """beta = 0 (the paper) leaves the random stream as a plain policy would: the mixture
    draws nothing, so a run with mixing off is the run without it."""
    after = _next_draw_after(ExpertMixing(_constant_policy(1), beta=0.0), 6, seed=3)
    torch.manual_seed(3)
    assert torch.equal(after, torch.rand(1))


def test_the_version_stamp_is_int64_and_a_continuous_expert_keeps_the_policy_dtype():
    """A continuous action ``[B, A]`` is replaced whole by the expert's, in the policy's
    dtype (a float64 label does not turn the action into float64)."""
    net = TensorDictModule(lambda x: torch.full((x.shape[0], 2), -1.0), ["observation"], ["action"])
    mix = ExpertMixing(net, beta=1.0)
    expert = torch.tensor([[0.25, 0.5], [1.0, 2.0], [3.0, 4.0]], dtype=torch.float64)
    out = mix(TensorDict({"observation": torch.zeros(3, 3), "expert_action": expert}, [3]))
    assert out["action"].dtype == torch.float32
    assert out["action"].tolist() == expert.tolist()
    assert out["policy_version"].dtype == torch.int64 and out["expert_acted"].all()


def test_noise_replaces_the_acting_action_exactly_where_its_draw_falls():
    from torchrl.data import Categorical

    spec = Categorical(7)
    mix = ExpertMixing(_constant_policy(0), beta=0.5, noise=0.25, action_spec=spec)
    td = TensorDict({"observation": torch.zeros(256, 3), "expert_action": torch.full((256,), 1)}, [256])
    torch.manual_seed(11)
    out = mix(td)
    torch.manual_seed(11)  # the same draws, in the same order: beta's, noise's, the actions
    take = torch.rand(256) < 0.5
    swap = torch.rand(256) < 0.25
    random = spec.rand((256,))
    expected = torch.where(swap, random, take.long())
    assert torch.equal(out["action"], expected) and torch.equal(out["noise_acted"], swap)
    assert torch.equal(out["expert_acted"], take & ~swap)  # a swapped step is noise's
    assert 40 < int(swap.sum()) < 90  # 64 expected: the draw is the documented one
    assert {"beta", "noise", "version"} <= set(mix.state_dict())
    assert mix.out_keys[-1] == "noise_acted"


def test_noise_on_the_expert_replaces_only_the_steps_the_expert_was_to_act():
    """DART's form: the same draws as ``noise_on="all"``, but a swap lands only where the
    beta draw gave the step to the expert; the policy's own steps are never replaced."""
    from torchrl.data import Categorical

    spec = Categorical(7)
    td = TensorDict({"observation": torch.zeros(256, 3), "expert_action": torch.full((256,), 1)}, [256])
    mix = ExpertMixing(_constant_policy(0), beta=0.5, noise=0.25, action_spec=spec, noise_on="expert")
    torch.manual_seed(11)
    out = mix(td.clone())
    torch.manual_seed(11)
    take = torch.rand(256) < 0.5
    swap = (torch.rand(256) < 0.25) & take
    random = spec.rand((256,))
    expected = torch.where(swap, random, take.long())
    assert torch.equal(out["action"], expected) and torch.equal(out["noise_acted"], swap)
    assert torch.equal(out["expert_acted"], take & ~swap)
    assert 15 < int(swap.sum()) < 50  # 32 expected: a quarter of the expert's half
    assert not out["noise_acted"][~take].any()  # against the "all" form's swaps there
    # beta 0: the policy alone acts, so no step is replaced however large the noise
    alone = ExpertMixing(_constant_policy(3), beta=0.0, noise=1.0, action_spec=spec, noise_on="expert")
    out = alone(td.clone())
    assert not out["noise_acted"].any() and bool((out["action"] == 3).all())
    with pytest.raises(ValueError, match=r"noise_on must be one of \('all', 'expert'\), got 'policy'"):
        ExpertMixing(_constant_policy(0), noise=0.1, action_spec=spec, noise_on="policy")


def test_a_marked_noise_at_zero_writes_its_key_and_draws_nothing():
    """``mark_noise`` (a scheduled noise): at 0 the step writes ``noise_acted`` all False
    and draws nothing, so a window's steps keep one key set while the schedule moves."""
    from torchrl.data import Categorical

    mix = ExpertMixing(_constant_policy(2), beta=0.0, noise=0.0, action_spec=Categorical(7),
                       mark_noise=True)
    assert mix.out_keys[-1] == "noise_acted"
    after = _next_draw_after(mix, 5, seed=4)
    torch.manual_seed(4)
    assert torch.equal(after, torch.rand(1))  # no draw at 0
    out = mix(TensorDict({"observation": torch.zeros(5, 3), "expert_action": torch.zeros(5, dtype=torch.long)}, [5]))
    assert not out["noise_acted"].any() and out["action"].tolist() == [2] * 5
    mix.noise.fill_(1.0)  # the schedule moved: every action is now a draw
    torch.manual_seed(0)
    out = mix(TensorDict({"observation": torch.zeros(5, 3), "expert_action": torch.zeros(5, dtype=torch.long)}, [5]))
    assert bool(out["noise_acted"].all())
    with pytest.raises(ValueError, match="needs an action spec"):
        ExpertMixing(_constant_policy(0), mark_noise=True)


def test_noise_draws_from_the_policy_s_own_spec_continuous_ones_inside_the_box():
    from memnav_rl.modules import make_policy

    policy = make_policy("ff", obs_dim=3, num_actions=2, hidden=8, action="continuous",
                         action_low=[0.0, -1.5], action_high=[1.0, 1.5])
    mix = ExpertMixing(policy, noise=1.0)
    torch.manual_seed(0)
    with torch.no_grad():
        out = mix(TensorDict({"observation": torch.zeros(500, 3),
                              "expert_action": torch.zeros(500, 2)}, [500]))
    action = out["action"]
    assert bool(out["noise_acted"].all()) and not out["expert_acted"].any()
    assert bool(((action >= torch.tensor([0.0, -1.5])) & (action <= torch.tensor([1.0, 1.5]))).all())
    # uniform on the box: each dimension's mean near the box's centre, and spread over it
    assert action.mean(0).tolist() == pytest.approx([0.5, 0.0], abs=0.1)
    assert float(action[:, 1].min()) < -1.3 and float(action[:, 1].max()) > 1.3
    discrete = ExpertMixing(make_policy("ff", obs_dim=3, num_actions=7, hidden=8), noise=1.0)
    torch.manual_seed(0)
    picks = discrete(TensorDict({"observation": torch.zeros(700, 3),
                                 "expert_action": torch.zeros(700, dtype=torch.long)}, [700]))["action"]
    assert sorted(picks.unique().tolist()) == list(range(7))


def test_bad_noise_is_refused_and_zero_noise_draws_nothing():
    with pytest.raises(ValueError, match=r"noise must lie in \[0, 1\], got 1.5"):
        ExpertMixing(_constant_policy(0), noise=1.5)
    with pytest.raises(ValueError, match=r"noise=0\.1 needs an action spec"):
        ExpertMixing(_constant_policy(0), noise=0.1)
    mix = ExpertMixing(_constant_policy(0), beta=0.3)
    after = _next_draw_after(mix, 8, seed=2)
    torch.manual_seed(2)
    torch.rand(8)  # beta's draw only
    assert torch.equal(after, torch.rand(1)) and "noise_acted" not in mix.out_keys
