"""make_policy: the four architectures as TorchRL actors, in rollouts and collectors."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import Compose, TensorDictPrimer
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode

from memnav_rl.modules import ARCHS, make_policy

SMALL = {"memory_size": 16, "word_size": 8}  # keeps the DNC tests fast


def _policy(arch, **kw):
    torch.manual_seed(0)
    extra = SMALL if arch.startswith("dnc") else {}
    return make_policy(arch, **{**extra, **kw})


class _ToyEnv(EnvBase):
    """Batched env with a [B, 145] random observation; episodes end after 2..6 steps."""

    def __init__(self, batch=3, obs_dim=145, seed=0):
        super().__init__(batch_size=torch.Size([batch]))
        self.observation_spec = Composite(
            observation=Unbounded((batch, obs_dim)),
            is_init=Categorical(2, (batch, 1), dtype=torch.bool),
            shape=(batch,),
        )
        self.action_spec = Categorical(4, (batch,))
        self.reward_spec = Unbounded((batch, 1))
        self._gen = torch.Generator().manual_seed(seed)
        self._t = torch.zeros(batch, dtype=torch.long)
        self._len = torch.full((batch,), 3)

    def _out(self, is_init, done):
        obs = torch.randn(
            *self.batch_size, self.observation_spec["observation"].shape[-1], generator=self._gen
        )
        return TensorDict(
            {"observation": obs, "is_init": is_init, "done": done, "terminated": done.clone()},
            self.batch_size,
        )

    def _reset(self, td):
        n = self.batch_size[0]
        mask = torch.ones(n, dtype=torch.bool)
        if td is not None and "_reset" in td.keys():
            mask = td["_reset"].reshape(n)
        self._t[mask] = 0
        self._len[mask] = torch.randint(2, 7, (int(mask.sum()),), generator=self._gen)
        return self._out(mask.unsqueeze(-1).clone(), torch.zeros(n, 1, dtype=torch.bool))

    def _step(self, td):
        self._t += 1
        done = (self._t >= self._len).unsqueeze(-1)
        out = self._out(torch.zeros_like(done), done)
        out["reward"] = td["action"].float().unsqueeze(-1)
        return out

    def _set_seed(self, seed):
        self._gen.manual_seed(seed or 0)


def _obs(batch=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"observation": torch.randn(batch, 145, generator=g)}, [batch])


# --- construction and errors ------------------------------------------------------------


def test_unknown_arch_bad_sizes_and_kwargs_raise_value_error():
    with pytest.raises(ValueError, match="arch must be one of"):
        make_policy("gtrxl")
    with pytest.raises(ValueError, match="obs_dim"):
        make_policy("ff", obs_dim=0)
    with pytest.raises(ValueError, match="memory_size"):
        make_policy("lstm", memory_size=8)
    with pytest.raises(ValueError, match="l2_lambda"):
        make_policy("dnc", l2_lambda=0.1)


@pytest.mark.parametrize("arch", ARCHS)
def test_wrong_observation_size_raises(arch):
    policy = _policy(arch)
    td = TensorDict({"observation": torch.zeros(2, 144)}, [2])
    with pytest.raises(ValueError, match="observation"):
        policy(td)


@pytest.mark.parametrize("arch", ["lstm", "dnc"])
def test_wrong_state_shape_raises(arch):
    policy = _policy(arch)
    td = _obs(2)
    key = "recurrent_state_h" if arch == "lstm" else ("dnc", "memory")
    td[key] = torch.zeros(2, 3, 3)
    td["is_init"] = torch.zeros(2, 1, dtype=torch.bool)
    with pytest.raises(ValueError, match="shape"):
        policy(td)


# --- outputs and exploration -----------------------------------------------------------


@pytest.mark.parametrize("arch", ARCHS)
def test_outputs_features_logits_action(arch):
    policy = _policy(arch)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = policy(_obs(5))
    assert td["features"].shape == (5, 128) and td["features"].dtype == torch.float32
    assert td["logits"].shape == (5, 4)
    assert td["action"].shape == (5,) and td["action"].dtype == torch.int64
    readout = policy.module[0].module[-1].module  # the linear readout layer
    torch.testing.assert_close(td["logits"], readout(td["features"]))
    assert torch.equal(td["action"], td["logits"].argmax(-1))
    if arch in ("lstm", "gru"):
        assert (td["features"].abs() <= 1).all()
    else:
        assert (td["features"] >= 0).all()


def test_random_exploration_samples_from_the_softmax():
    policy = _policy("ff")
    obs = _obs(1).expand(4000).clone()
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = policy(obs)
    probs = torch.softmax(td["logits"][0], -1)
    freq = torch.bincount(td["action"], minlength=4).float() / 4000
    torch.testing.assert_close(freq, probs, atol=0.03, rtol=0)
    assert len(td["action"].unique()) > 1


def test_ff_has_no_recurrent_state():
    policy = _policy("ff")
    assert not policy.recurrent
    assert set(policy.in_keys) == {"observation"}
    assert not any(isinstance(k, tuple) and k[0] == "next" for k in policy.out_keys)
    primer = policy.make_tensordict_primer()
    assert isinstance(primer, TensorDictPrimer) and len(list(primer.primers.keys(True, True))) == 0
    # the same observation gives the same logits whatever came before
    env = TransformedEnv(_ToyEnv(), primer)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        data = env.rollout(6, policy, break_when_any_done=False)
        again = policy(data.select("observation").clone())
    torch.testing.assert_close(again["logits"], data["logits"])


# --- recurrent mode ----------------------------------------------------------------------


@pytest.mark.parametrize("arch", ["lstm", "dnc"])
def test_sequential_rollout_equals_recurrent_mode_with_mid_resets(arch):
    policy = _policy(arch)
    env = TransformedEnv(_ToyEnv(batch=3), policy.make_tensordict_primer())
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        data = env.rollout(10, policy, break_when_any_done=False)
    assert data["is_init"][:, 1:].any(), "the rollout must reset in the middle"
    inputs = data.select("observation", "is_init", *policy.in_keys[1:], strict=False)
    with set_recurrent_mode(True), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = policy(inputs.clone())
    torch.testing.assert_close(out["features"], data["features"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(out["logits"], data["logits"], atol=1e-5, rtol=1e-5)


# --- TorchRL integration ----------------------------------------------------------------


@pytest.mark.parametrize("arch", ARCHS)
def test_collector_registers_the_primer_once(arch):
    policy = _policy(arch)
    collector = Collector(
        _ToyEnv(),
        policy,
        frames_per_batch=12,
        total_frames=24,
        auto_register_policy_transforms=True,
    )
    transform = getattr(collector.env, "transform", None)
    transforms = [transform] if isinstance(transform, TensorDictPrimer) else list(transform or [])
    primers = [t for t in transforms if isinstance(t, TensorDictPrimer)]
    assert len(primers) == (0 if arch == "ff" else 1)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    for key in ("features", "logits", "action"):
        assert key in batches[0].keys()
    if arch.startswith("dnc"):
        assert batches[0]["next", "dnc", "link"].shape == (3, 4, 16, 16)
    if arch == "lstm":
        assert batches[0]["next", "recurrent_state_h"].shape == (3, 4, 1, 128)


@pytest.mark.parametrize("arch", ["ff", "lstm", "dnc"])
def test_rollout_in_gridnav_env(arch):
    from memnav_rl.envs import GridNavEnv, MapSpec

    policy = _policy(arch)
    maps = [MapSpec("cul_de_sac", 4, 0), MapSpec("parallel_walls", 6, 90)]
    env = TransformedEnv(GridNavEnv(maps, batch_size=[2], seed=0), policy.make_tensordict_primer())
    with torch.no_grad():
        data = env.rollout(5, policy, break_when_any_done=False)
    assert data["action"].shape == (2, 5)
    assert ((data["action"] >= 0) & (data["action"] < 4)).all()


# --- regularized DNC, config, dtype ------------------------------------------------------


def test_dnc_reg_penalty_touches_only_the_named_group():
    policy = _policy("dnc_reg")
    assert policy.l2_lambda == 0.1
    names = [n for n, _ in policy.regularized_named_parameters()]
    expected = [
        n
        for n, _ in policy.named_parameters()
        if ".controller." in n or ".interface_layer." in n or n.startswith("module.0.module.2.")
    ]
    assert names == expected and len(names) == 8  # LSTM (4), interface (2), fourth layer (2)
    penalty = policy.penalty()
    by_hand = 0.1 * sum(
        float((p.detach() ** 2).sum()) for _, p in policy.regularized_named_parameters()
    )
    assert penalty.item() > 0
    assert abs(penalty.item() - by_hand) < 1e-4 * by_hand
    penalty.backward()
    in_group = set(names)
    for name, p in policy.named_parameters():
        if name in in_group:
            torch.testing.assert_close(p.grad, 2 * 0.1 * p.detach())
        else:
            assert p.grad is None or p.grad.abs().sum() == 0, name


@pytest.mark.parametrize("arch", ["ff", "lstm", "dnc"])
def test_other_archs_have_no_penalty(arch):
    policy = _policy(arch)
    assert policy.l2_lambda == 0 and policy.regularized_parameters() == []
    assert policy.penalty().item() == 0


@pytest.mark.parametrize("arch", ARCHS)
def test_config_rebuilds_the_same_policy(arch):
    policy = _policy(arch)
    clone = make_policy(**policy.config)
    clone.load_state_dict(policy.state_dict())
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a, b = policy(_obs(3)), clone(_obs(3))
    torch.testing.assert_close(a["logits"], b["logits"])


@pytest.mark.parametrize("arch", ARCHS)
def test_to_float64_moves_every_parameter_buffer_and_primer(arch):
    policy = _policy(arch).to(torch.float64)
    assert all(p.dtype == torch.float64 for p in policy.parameters())
    assert all(b.dtype == torch.float64 for b in policy.buffers())
    td = TensorDict({"observation": torch.randn(2, 145, dtype=torch.float64)}, [2])
    out = policy(td)
    assert out["logits"].dtype == torch.float64 and out["features"].dtype == torch.float64
    for spec in policy.make_tensordict_primer().primers.values(True, True):
        assert spec.dtype == torch.float64


@pytest.mark.parametrize("arch", ["ff", "lstm", "dnc"])
def test_a_float64_policy_on_float32_observations_names_the_fix(arch):
    policy = _policy(arch).to(torch.float64)
    td = TensorDict({"observation": torch.randn(2, 145)}, [2])  # float32, as the default env
    with pytest.raises(TypeError, match=r"torch\.float32 but the policy's parameters are "
                       r"torch\.float64.*GridNavEnv\(\.\.\., dtype=torch\.float64\)"):
        policy(td)


# --- TorchRL losses that need the behaviour log-prob (PPO's action_log_prob) ----------------


def _tiny(arch, **kw):
    torch.manual_seed(0)
    extra = {"memory_size": 6, "word_size": 4, "num_reads": 1} if arch.startswith("dnc") else {}
    return make_policy(arch, hidden=16, **{**extra, **kw})


def test_return_log_prob_writes_the_log_prob_of_the_action_taken():
    policy = _tiny("ff", return_log_prob=True)
    assert policy.config["return_log_prob"] is True
    assert make_policy(**policy.config).log_prob_keys == ["action_log_prob"]
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        td = policy(_obs(6))
    by_hand = torch.log_softmax(td["logits"], -1).gather(-1, td["action"][:, None])[:, 0]
    torch.testing.assert_close(td["action_log_prob"], by_hand)
    assert "action_log_prob" not in _tiny("ff")(_obs(2)).keys()  # the default is unchanged
    renamed = _tiny("ff", return_log_prob=True, action_key="act")
    assert renamed.log_prob_keys == ["act_log_prob"]
    with pytest.raises(TypeError, match="return_log_prob"):
        make_policy("ff", return_log_prob=1)


@pytest.mark.parametrize("arch", ["lstm", "dnc"])
def test_ppo_as_the_tutorials_write_it_runs_with_a_memory_policy(arch):
    """Collector, GAE with a small value network, ClipPPOLoss: finite losses, and before the
    first update the log-prob recomputed in recurrent mode equals the collected one (ratio 1)."""
    from torchrl.modules import MLP, ValueOperator
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    policy = _tiny(arch, return_log_prob=True)
    torch.manual_seed(1)
    value = ValueOperator(MLP(in_features=145, out_features=1, num_cells=[8]), ["observation"])
    env = TransformedEnv(_ToyEnv(batch=3), policy.make_tensordict_primer())
    collector = Collector(env, policy, frames_per_batch=3 * 8, total_frames=3 * 8 * 2)
    advantage = GAE(gamma=0.99, lmbda=0.95, value_network=value)
    loss_module = ClipPPOLoss(policy, value)
    optim = torch.optim.Adam(loss_module.parameters(), lr=1e-3)
    for i, data in enumerate(collector):
        assert data.batch_size == (3, 8) and data["is_init"][:, 1:].any()
        with set_recurrent_mode(True):
            advantage(data)
            if i == 0:  # the behaviour policy is the current one: ratio exactly 1
                with torch.no_grad():
                    recomputed = policy.get_dist(data.clone()).log_prob(data["action"])
                torch.testing.assert_close(recomputed, data["action_log_prob"], atol=1e-5, rtol=0)
            for _ in range(2):
                losses = loss_module(data)
                total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
                assert all(torch.isfinite(v).all() for v in losses.values())
                if i == 0 and _ == 0:
                    assert abs(float(losses["max_ratio"]) - 1) < 1e-5
                    assert abs(float(losses["mean_ratio"]) - 1) < 1e-5
                    assert float(losses["clip_fraction"]) == 0
                optim.zero_grad()
                total.backward()
                optim.step()
    collector.shutdown()


# --- a missing "is_init" is an error, never read as "no reset" ------------------------------


@pytest.mark.parametrize("arch", ["lstm", "dnc"])
def test_gym_env_without_init_tracker_raises_naming_the_fix(arch):
    """torchrl's GymEnv writes no "is_init": the policy must refuse to guess (it used to
    read "no reset" and the logits recomputed in training differed from the collected)."""
    from torchrl.envs import GymEnv, InitTracker

    import memnav_rl  # noqa: F401  (registers the Gymnasium ids)

    policy = _tiny(arch)
    env = TransformedEnv(
        GymEnv("memnav_rl/CulDeSac-v0", categorical_action_encoding=True),
        policy.make_tensordict_primer(),
    )
    env.set_seed(0)
    with torch.no_grad(), pytest.raises(KeyError, match="InitTracker"):
        env.rollout(3, policy)
    fixed = TransformedEnv(
        GymEnv("memnav_rl/CulDeSac-v0", categorical_action_encoding=True),
        Compose(InitTracker(), policy.make_tensordict_primer()),
    )
    fixed.set_seed(0)
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        data = fixed.rollout(60, policy, break_when_any_done=False)
    assert data["is_init"][1:].any(), "the rollout must cross an episode boundary"
    inputs = data.exclude("logits", "features", "action").unsqueeze(0)
    with torch.no_grad(), set_recurrent_mode(True):
        again = policy(inputs)
    torch.testing.assert_close(again["logits"][0], data["logits"], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("arch", ["lstm", "dnc"])
def test_missing_is_init_with_a_state_raises_and_a_bare_call_starts_from_zero(arch):
    policy = _tiny(arch)
    td = _obs(3)
    for key, spec in policy.make_tensordict_primer().primers.items(True, True):
        td.set(key, torch.zeros(3, *spec.shape))
    with pytest.raises(KeyError, match="is_init"):
        policy(td.clone())
    with set_recurrent_mode(True), pytest.raises(KeyError, match="InitTracker"):
        policy(td.clone().unsqueeze(1))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        bare = policy(_obs(3))
        flagged = policy(td.set("is_init", torch.ones(3, 1, dtype=torch.bool)))
    torch.testing.assert_close(bare["logits"], flagged["logits"])


# --- renaming keys, and collisions refused ---------------------------------------------------


@pytest.mark.parametrize("arch", ARCHS)
def test_every_key_can_be_renamed_and_the_numbers_stay(arch):
    policy = _tiny(arch)
    names = {
        "observation_key": "obs",
        "features_key": ("out", "psi"),
        "logits_key": ("out", "z"),
        "action_key": "act",
        "hidden_key": "inner",
        "state_key": ("mem", "a"),
        "is_init_key": "first",
    }
    renamed = _tiny(arch, **names)
    assert make_policy(**renamed.config).config == renamed.config
    renamed.load_state_dict(policy.state_dict())
    env = TransformedEnv(_ToyEnv(batch=3), policy.make_tensordict_primer())
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        data = env.rollout(6, policy, break_when_any_done=False)
    # the same steps, fed step by step to the renamed policy under its own keys
    state = None
    for t in range(6):
        td = TensorDict(
            {"obs": data["observation"][:, t], "first": data["is_init"][:, t]}, [3]
        )
        if state is not None:
            td.update(state)
        out = renamed(td)
        torch.testing.assert_close(out["out", "z"], data["logits"][:, t])
        torch.testing.assert_close(out["out", "psi"], data["features"][:, t])
        assert torch.equal(out["act"], data["action"][:, t])
        state = out.get("next", None)
        if renamed.recurrent:
            assert all(k[0] == "mem" for k in renamed.state_keys)
            assert not any(isinstance(k, tuple) and k[0] in ("dnc", "hidden") for k in out.keys(True))
    primer_keys = set(renamed.make_tensordict_primer().primers.keys(True, True))
    assert primer_keys == set(renamed.state_keys)


def test_colliding_keys_are_refused_naming_both():
    with pytest.raises(ValueError, match=r"features_key.*logits_key"):
        make_policy("ff", features_key="z", logits_key="z")
    with pytest.raises(ValueError, match=r"observation_key.*hidden_key"):
        make_policy("lstm", observation_key=("hidden", "obs"))
    with pytest.raises(ValueError, match="is_init_key"):
        make_policy("dnc", state_key="m", is_init_key=("m", "first"))
    with pytest.raises(TypeError, match="state_key"):
        make_policy("dnc", state_key=3)


def test_two_recurrent_policies_in_one_model_need_their_own_state_keys():
    from tensordict.nn import TensorDictSequential

    from memnav_rl.modules import recurrent_state_keys

    a = _tiny("dnc", logits_key="za", features_key="fa", action_key="aa", hidden_key="ha")
    b = _tiny("lstm", logits_key="zb", features_key="fb", action_key="ab", hidden_key="hb")
    both = TensorDictSequential(a, b)
    assert len(recurrent_state_keys(both)) == 9 + 2
    clash = _tiny("dnc", logits_key="zc", features_key="fc", action_key="ac", hidden_key="hc")
    with pytest.raises(ValueError, match=r"both keep state under \('dnc', 'memory'\)"):
        recurrent_state_keys(TensorDictSequential(a, clash))
    own = _tiny(
        "dnc", logits_key="zc", features_key="fc", action_key="ac", hidden_key="hc", state_key="d2"
    )
    assert len(recurrent_state_keys(TensorDictSequential(a, own))) == 18


@pytest.mark.parametrize("arch", ["dnc", "dnc_reg"])
def test_dnc_primer_gives_the_stock_primers_data_at_partial_resets(arch):
    """The DNC's primer writes a broadcast zero at partial resets (no full-size zeros);
    the collected data are those of torchrl's own TensorDictPrimer, bit for bit."""
    policy = _tiny(arch)
    ours = policy.make_tensordict_primer()
    stock = TensorDictPrimer(ours.primers.clone(), expand_specs=True)
    runs = []
    for primer in (stock, ours):
        collector = Collector(
            TransformedEnv(_ToyEnv(batch=3), primer), policy, frames_per_batch=30, total_frames=30
        )
        collector.set_seed(0)
        torch.manual_seed(0)
        runs.append(next(iter(collector)))
        collector.shutdown()
    a, b = runs
    assert a["is_init"][:, 1:].any() and not a["is_init"][:, 1:].all()  # partial resets
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key
    assert (a["dnc", "link"][a["is_init"][..., 0]] == 0).all()  # zero state after a reset


# --- the continuous action head (the SE(2) robot's (v, omega)) -----------------------------

SE2_LOW, SE2_HIGH = [0.0, -1.5], [1.0, 1.5]


def _continuous(arch, **kw):
    return _policy(arch, num_actions=2, action="continuous", action_low=SE2_LOW,
                   action_high=SE2_HIGH, **kw)


@pytest.mark.parametrize("arch", ARCHS)
def test_continuous_head_writes_the_squashed_mean_and_stays_in_the_box(arch):
    kw = {"context": 4} if arch == "transformer" else {}
    policy = _continuous(arch, **kw)
    head = policy.module[0][-1].module  # the readout: tanh-squashed linear + log-std
    td = _obs(batch=64)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = policy(td.clone())
    feats = out["features"]
    low, high = torch.tensor(SE2_LOW), torch.tensor(SE2_HIGH)
    expected = (high + low) / 2 + (high - low) / 2 * torch.tanh(feats @ head.linear.weight.T
                                                                 + head.linear.bias)
    torch.testing.assert_close(out["loc"], expected)
    torch.testing.assert_close(out["action"], out["loc"])  # deterministic mode = the mean
    torch.testing.assert_close(out["scale"], ((high - low) / 2 * torch.exp(torch.tensor(-1.0)))
                               .expand(64, 2))
    with set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(1)
        sampled = policy(td.clone())["action"]
    assert sampled.dtype == torch.float32 and sampled.shape == (64, 2)
    assert bool(((sampled >= low) & (sampled <= high)).all())
    assert not torch.allclose(sampled, out["loc"])  # a draw, not the mean


def test_continuous_draws_follow_the_gaussian_inside_the_box_and_clip_outside():
    policy = _continuous("ff")
    td = _obs(batch=1).expand(20000).clone()
    torch.manual_seed(0)
    with set_exploration_type(ExplorationType.RANDOM):
        out = policy(td)
    loc, scale, a = out["loc"][0], out["scale"][0], out["action"]
    # the inner part of the draws is the Gaussian's: its median is loc, and the share of
    # draws clipped at each bound equals the Gaussian mass beyond it
    normal = torch.distributions.Normal(loc, scale)
    for i in range(2):
        below = float((a[:, i] == SE2_LOW[i]).float().mean())
        above = float((a[:, i] == SE2_HIGH[i]).float().mean())
        assert below == pytest.approx(float(normal.cdf(torch.tensor(SE2_LOW))[i]), abs=0.01)
        assert above == pytest.approx(1 - float(normal.cdf(torch.tensor(SE2_HIGH))[i]), abs=0.01)
        assert float(a[:, i].median()) == pytest.approx(float(loc[i]), abs=0.02)


def test_continuous_config_rebuilds_and_unknown_action_is_refused():
    policy = _continuous("lstm")
    rebuilt = make_policy(**policy.config)
    rebuilt.load_state_dict(policy.state_dict())
    assert policy.config["action"] == "continuous"
    assert policy.config["action_high"] == SE2_HIGH
    td = _obs()
    td["is_init"] = torch.ones(4, 1, dtype=torch.bool)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.testing.assert_close(rebuilt(td.clone())["action"], policy(td.clone())["action"])
    assert "action" not in make_policy("ff").config  # the discrete default is unchanged
    with pytest.raises(ValueError, match=r"action must be one of \('discrete', 'continuous'\), got 'gaussian'"):
        make_policy("ff", action="gaussian")
    with pytest.raises(ValueError, match="action_high must exceed action_low"):
        make_policy("ff", num_actions=2, action="continuous", action_low=[0, 1], action_high=[1, 1])
    with pytest.raises(ValueError, match="action_low must hold 2 finite floats"):
        make_policy("ff", num_actions=2, action="continuous", action_low=[0, 1, 2])
    with pytest.raises(ValueError, match="action_low/action_high are for action='continuous'"):
        make_policy("ff", action_low=[0.0])


@pytest.mark.parametrize("arch", ["ff", "lstm", "dnc", "dnc_reg"])
def test_continuous_policy_drives_the_se2_env(arch):
    import math

    from memnav_rl import SE2Expert, SE2NavEnv

    env = TransformedEnv(SE2NavEnv("train", batch_size=[3], seed=0), SE2Expert())
    policy = _policy(arch, obs_dim=146, num_actions=2, action="continuous",
                     action_low=[0.0, -math.pi / 2], action_high=[1.0, math.pi / 2])
    env.append_transform(policy.make_tensordict_primer())
    torch.manual_seed(0)
    td = env.rollout(8, policy, break_when_any_done=False)
    assert td["action"].shape == (3, 8, 2)
    assert bool(env.action_spec.is_in(td["action"][:, 0]))
    assert bool((td["next", "pose"] != td["pose"]).any())  # the robot moved
    assert bool(policy.regularized_parameters()) == (arch == "dnc_reg")


@pytest.mark.parametrize("arch", ARCHS)
def test_intermediate_keys_are_the_outputs_under_hidden_key(arch):
    """What a call writes under the hidden prefix, found by running it, renamed with it."""
    for hidden_key, prefix in (("hidden", ("hidden",)), (("inner", "layers"), ("inner", "layers"))):
        policy = make_policy(arch, hidden=16, hidden_key=hidden_key)
        td = TensorDict(
            {"observation": torch.randn(3, 145), "is_init": torch.ones(3, 1, dtype=torch.bool)},
            [3],
        )
        with torch.no_grad():
            out = policy(td)
        written = sorted(k for k in out.keys(True, True) if k[: len(prefix)] == prefix)
        assert sorted(policy.intermediate_keys) == written
        assert (arch == "ff") == (written == [])


# --- the direct backbone call ------------------------------------------------------------


def _same_outputs(a, b):
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a.get(key), b.get(key)), key


_HEADS = {
    "discrete": {},
    "log_prob": {"return_log_prob": True},
    "gaussian": {"num_actions": 2, "action": "continuous"},
    "mixture": {"num_actions": 2, "action": "continuous", "continuous_head": "mixture"},
}


@pytest.mark.parametrize("head", list(_HEADS))
@pytest.mark.parametrize("arch", ARCHS)
def test_the_direct_backbone_call_equals_the_wrapped_one_bit_for_bit(arch, head):
    """Steps with the state carried and episodes restarting, then the recurrent window
    and its gradients: the same keys and the same tensors (torch.equal) with
    direct_backbone on as through tensordict's per-layer wrappers, actions drawn from the
    same seed alike."""
    runs = []
    for direct in (True, False):
        policy = _tiny(arch, **_HEADS[head])
        policy.direct_backbone = direct
        g = torch.Generator().manual_seed(3)
        td = TensorDict(
            {"observation": torch.randn(4, 145, generator=g),
             "is_init": torch.ones(4, 1, dtype=torch.bool)}, [4],
        )  # fmt: skip
        with torch.no_grad():  # the zero state at every key, as a primer would write it
            first = policy(td.clone()).get("next", TensorDict({}, [4]))
        td.update(first.apply(torch.zeros_like))
        steps = []
        torch.manual_seed(7)
        with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
            for t in range(4):
                out = policy(td.clone())
                steps.append(out)
                td = out.get("next", TensorDict({}, [4])).clone().update(
                    {"observation": torch.randn(4, 145, generator=g),
                     "is_init": torch.tensor([[t == 1], [False], [t == 2], [False]])}
                )  # fmt: skip
        window = torch.stack([s.exclude("next", "action", "action_log_prob") for s in steps], 1)
        with set_recurrent_mode(True), set_exploration_type(ExplorationType.DETERMINISTIC):
            trained = policy(window.clone())
        key = "loc" if head in ("gaussian", "mixture") else "logits"
        trained[key].square().sum().backward()
        runs.append((steps, trained, [p.grad for p in policy.parameters()]))
    (steps_a, trained_a, grads_a), (steps_b, trained_b, grads_b) = runs
    for a, b in zip(steps_a, steps_b):
        _same_outputs(a, b)
    _same_outputs(trained_a.detach(), trained_b.detach())
    for a, b in zip(grads_a, grads_b):
        assert (a is None) == (b is None) and (a is None or torch.equal(a, b))


def test_a_hook_on_a_backbone_layer_still_fires_on_the_direct_call():
    policy = _tiny("dnc")
    seen = []
    front = policy.det_part.module[0].module[0]  # obs -> FC -> FC, a TensorDictModule
    front.register_forward_hook(lambda mod, args, out: seen.append(out["hidden", "fc2"].shape))
    with torch.no_grad():
        policy(TensorDict({"observation": torch.randn(3, 145),
                           "is_init": torch.ones(3, 1, dtype=torch.bool)}, [3]))
    assert seen == [torch.Size([3, 16])]
