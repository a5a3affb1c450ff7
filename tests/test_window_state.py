"""memnav_rl.modules.window_state: collected batches keep each window's start state once."""

import math

import pytest
import torch

from memnav_rl.objectives import DAggerLoss


def _collect_windows(
    arch, collector_cls, windows=3, batch=4, steps=5, max_steps=6, primer=True, **kwargs
):
    """``windows`` [batch, steps] windows of a small-memory policy on GridNav, seeded
    (``primer=False``: the env does not carry the recurrent state)."""
    from torchrl.envs import TransformedEnv
    from torchrl.envs.utils import ExplorationType

    from memnav_rl.envs import GridNavEnv, map_set
    from memnav_rl.experts import AStarExpert
    from memnav_rl.modules import make_policy

    torch.manual_seed(0)
    extra = {"memory_size": 12, "word_size": 6} if arch.startswith("dnc") else {}
    policy = make_policy(arch, hidden=24, **extra)
    env = TransformedEnv(
        GridNavEnv(map_set("train")[:8], batch_size=[batch], max_steps=max_steps, seed=0),
        AStarExpert(),
    )
    if primer:
        env.append_transform(policy.make_tensordict_primer())
    torch.manual_seed(1)
    collector = collector_cls(
        env,
        policy,
        frames_per_batch=batch * steps,
        total_frames=batch * steps * windows,
        exploration_type=ExplorationType.RANDOM,
        **kwargs,
    )
    data = list(collector)
    collector.shutdown()
    return policy, data


def _bytes_per_frame(td) -> float:
    return sum(v.numel() * v.element_size() for v in td.values(True, True)) / td.numel()


@pytest.mark.parametrize("arch", ["dnc", "lstm"])
def test_slim_windows_give_the_loss_and_gradients_of_the_full_ones(arch):
    from torchrl.collectors import Collector

    from memnav_rl.modules import WINDOW_STATE_KEY
    from memnav_rl.trainers import WindowStateCollector

    policy, full = _collect_windows(arch, Collector)
    _, slim = _collect_windows(arch, WindowStateCollector)
    assert any(bool(w["is_init"][:, 1:].any()) for w in full), "need resets inside a window"
    assert any(bool(w["is_init"][:, 0].logical_not().any()) for w in full[1:]), (
        "need windows that start from a carried state"
    )
    loss = DAggerLoss(policy)
    for f, s in zip(full, slim):
        assert torch.equal(f["action"], s["action"])  # the same episodes were collected
        assert WINDOW_STATE_KEY in s.keys() and "next" in s.keys()
        assert not set(policy.state_keys) & set(s.keys(True, True))
        assert not {("next", *k) for k in policy.state_keys} & set(s.keys(True, True))
        grads = []
        for batch in (f, s):
            policy.zero_grad(set_to_none=True)
            out = loss(batch.clone())
            (out["loss_objective"] + out["loss_l2"]).backward()
            grads.append((out["loss_objective"].detach(), [p.grad.clone() for p in policy.parameters()]))
        (lf, gf), (ls, gs) = grads
        assert torch.equal(lf, ls)
        for a, b in zip(gf, gs):
            assert torch.equal(a, b)
    assert _bytes_per_frame(slim[0]) < _bytes_per_frame(full[0])


@pytest.mark.parametrize("arch", ["dnc", "lstm", "gru", "transformer", "lru"])
def test_a_collector_holding_the_state_collects_the_batches_of_an_env_carrying_it(arch):
    """Without the primer on the env the collector holds the state itself: every entry of
    every batch (actions, logits, the packed window-start state) is the same, bit for bit,
    and the env's steps never see a state entry."""
    from memnav_rl.modules import WINDOW_STATE_KEY
    from memnav_rl.trainers import WindowStateCollector

    policy, carried = _collect_windows(arch, WindowStateCollector, windows=8)
    _, held = _collect_windows(arch, WindowStateCollector, windows=8, primer=False)
    assert any(bool(w["is_init"][:, 1:].any()) for w in carried), "need resets inside a window"
    assert any(bool(w["is_init"][:, 0].any()) for w in carried[1:]), "need a reset at a start"
    assert any(bool(w["is_init"][:, 0].logical_not().any()) for w in carried[1:])
    for c, h in zip(carried, held):
        assert set(c.keys(True, True)) == set(h.keys(True, True))
        for key in c.keys(True, True):
            assert torch.equal(c[key], h[key]), key
    assert all(bool(h[WINDOW_STATE_KEY, "packed"].any()) for h in held[1:])  # not zeros
    assert not set(policy.state_keys) & set(held[0]["next"].keys(True, True))


def test_a_collector_holding_the_state_leaves_it_out_of_the_env():
    """The env's steps get no state entry, nor the empty "next" its update leaves (TorchRL
    merges a given "next" into every step's output), and no primer is on the env."""
    from torchrl.envs import TransformedEnv
    from torchrl.envs.utils import ExplorationType

    from memnav_rl.envs import GridNavEnv, map_set
    from memnav_rl.experts import AStarExpert
    from memnav_rl.modules import make_policy
    from memnav_rl.trainers import WindowStateCollector

    policy = make_policy("dnc", hidden=16, memory_size=6, word_size=4)
    env = TransformedEnv(
        GridNavEnv(map_set("train")[:4], batch_size=[2], max_steps=6, seed=0), AStarExpert()
    )
    seen = []
    step = env.step

    def spy(td):
        seen.append(set(td.keys(True)))  # leaves and nodes
        return step(td)

    env.step = spy
    collector = WindowStateCollector(
        env, policy, frames_per_batch=6, total_frames=12,
        exploration_type=ExplorationType.RANDOM, auto_register_policy_transforms=True,
    )
    transforms = [type(t).__name__ for t in collector.env.transform.modules()]
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2 and len(seen) >= 6
    state = set(policy.state_keys) | {("next", *k) for k in policy.state_keys}
    assert all(not (keys & state) for keys in seen)
    assert all("next" not in keys and "dnc" not in keys for keys in seen)
    # nor the inner layers' outputs, which the windows leave out too
    assert policy.intermediate_keys == [("hidden", "fc2"), ("hidden", "dnc")]
    assert all("hidden" not in keys for keys in seen)
    assert all("hidden" not in batch.keys() for batch in batches)
    assert all("features" in batch.keys() and "logits" in batch.keys() for batch in batches)
    assert "AStarExpert" in transforms and "TensorDictPrimer" not in transforms, transforms


@pytest.mark.parametrize("primer", [False, True])
def test_the_trainers_acting_policy_leaves_the_inner_layers_out_too(primer):
    """Behind the trainer's ExpertMixing (the workers' acting policy) the windows leave the
    inner layers' outputs out as for the bare policy: every other entry is the same, bit
    for bit, plus the mixing's own two."""
    from memnav_rl.trainers import ExpertMixing, WindowStateCollector

    class _Mixed(WindowStateCollector):
        def __init__(self, env, policy, **kwargs):
            super().__init__(env, ExpertMixing(policy), **kwargs)

    policy, bare = _collect_windows("dnc", WindowStateCollector, windows=4, primer=primer)
    _, mixed = _collect_windows("dnc", _Mixed, windows=4, primer=primer)
    assert policy.intermediate_keys == [("hidden", "fc2"), ("hidden", "dnc")]
    for b, m in zip(bare, mixed):
        assert "hidden" not in b.keys() and "hidden" not in m.keys()
        assert set(m.keys(True, True)) == set(b.keys(True, True)) | {
            "policy_version", "expert_acted"
        }
        for key in b.keys(True, True):
            assert torch.equal(b[key], m[key]), key


def test_a_partly_carried_state_is_refused():
    from torchrl.envs import TensorDictPrimer, TransformedEnv
    from torchrl.envs.utils import ExplorationType

    from memnav_rl.envs import GridNavEnv, map_set
    from memnav_rl.modules import make_policy
    from memnav_rl.trainers import WindowStateCollector

    policy = make_policy("lstm", hidden=8)
    primer = policy.make_tensordict_primer()
    key = next(iter(primer.primers.keys(True, True)))
    env = TransformedEnv(
        GridNavEnv(map_set("train")[:2], batch_size=[2], seed=0),
        TensorDictPrimer({key: primer.primers[key]}, expand_specs=True),
    )
    with pytest.raises(ValueError, match="part of the policy's recurrent state"):
        WindowStateCollector(env, policy, frames_per_batch=4, total_frames=4,
                             exploration_type=ExplorationType.RANDOM)


def test_slim_dnc_frame_holds_the_window_start_state_once():
    """Bytes per frame: the full storage holds the state twice per step; the slim one
    holds it once per window (S / T per frame) and leaves out the inner layers' outputs
    (fc2, H wide, and the DNC's, H + R·W); the rest of the frame is unchanged."""
    from torchrl.collectors import Collector

    from memnav_rl.trainers import WindowStateCollector

    policy, full = _collect_windows("dnc", Collector, windows=1)
    _, slim = _collect_windows("dnc", WindowStateCollector, windows=1)
    state = sum(
        math.prod(spec.shape) for spec in policy.make_tensordict_primer().primers.values(True, True)
    )
    n, w, r, h = 12, 6, 2, 24
    assert state == n * w + n + n * n + n + r * n + n + r * w + 2 * h
    f, s = _bytes_per_frame(full[0]), _bytes_per_frame(slim[0])
    inner = 4 * (h + h + r * w)
    assert f - s == pytest.approx(2 * 4 * state - 4 * math.ceil(state / 5) - 2 + inner)  # int16


def test_unpacking_refuses_a_batch_that_is_not_whole_windows():
    from memnav_rl.modules import unpack_window_state
    from memnav_rl.trainers import WindowStateCollector

    policy, slim = _collect_windows("dnc", WindowStateCollector, windows=1)
    with pytest.raises(ValueError, match="whole windows"):
        unpack_window_state(slim[0][:, 1:], policy)
    with pytest.raises(ValueError, match="another policy"):
        from memnav_rl.modules import make_policy

        unpack_window_state(slim[0], make_policy("dnc", hidden=24, memory_size=20, word_size=6))
    unpacked = unpack_window_state(slim[0], policy)
    link = unpacked["dnc", "link"]
    assert link.shape == (4, 5, 12, 12) and link.stride(1) == 0  # a view, no copy per step


@pytest.mark.parametrize("keep", [False, True])
def test_the_trainer_stores_window_starts_unless_asked_for_every_state(keep):
    import functools

    from torchrl.envs import TransformedEnv

    from memnav_rl.envs import GridNavEnv, map_set
    from memnav_rl.experts import AStarExpert
    from memnav_rl.modules import WINDOW_STATE_KEY, make_policy
    from memnav_rl.trainers import AsyncDAgger

    def env_fn(batch):
        return TransformedEnv(
            GridNavEnv(map_set("train")[:4], batch_size=[batch], max_steps=6, seed=0),
            AStarExpert(),
        )

    torch.manual_seed(0)
    policy = make_policy("dnc", hidden=16, memory_size=6, word_size=4, num_reads=1)
    trainer = AsyncDAgger(
        policy,
        functools.partial(env_fn, 2),
        mode="single",
        frames_per_batch=2 * 3,
        total_frames=2 * 3 * 2,
        progress_bar=False,
        keep_full_state=keep,
    )
    with trainer:
        batches = []
        for batch in trainer.collect():
            batches.append(batch)
            trainer.update(batch)
    assert len(batches) == 2
    keys = set(batches[-1].keys(True, True))
    assert (("dnc", "link") in keys) is keep
    assert (("next", "dnc", "link") in keys) is keep
    assert ((WINDOW_STATE_KEY, "packed") in keys) is not keep


def test_old_import_paths_of_the_collector_are_the_trainers_class():
    # WindowStateCollector moved from the modules wing to the trainers: its old paths stay.
    import memnav_rl.modules
    import memnav_rl.modules.window_state
    from memnav_rl.trainers.window_state import WindowStateCollector

    assert memnav_rl.modules.WindowStateCollector is WindowStateCollector
    assert memnav_rl.modules.window_state.WindowStateCollector is WindowStateCollector
