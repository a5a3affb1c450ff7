"""make_policy: the four architectures as TorchRL actors, in rollouts and collectors."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.transforms import TensorDictPrimer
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
        make_policy("gru")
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
    assert (td["features"] >= 0).all() if arch != "lstm" else (td["features"].abs() <= 1).all()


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
