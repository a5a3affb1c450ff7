"""memnav_rl.modules.window_state: collected batches keep each window's start state once."""

import math

import pytest
import torch

from memnav_rl.objectives import DAggerLoss


def _collect_windows(arch, collector_cls, windows=3, batch=4, steps=5, max_steps=6):
    """``windows`` [batch, steps] windows of a small-memory policy on GridNav, seeded."""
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
    env.append_transform(policy.make_tensordict_primer())
    torch.manual_seed(1)
    collector = collector_cls(
        env,
        policy,
        frames_per_batch=batch * steps,
        total_frames=batch * steps * windows,
        exploration_type=ExplorationType.RANDOM,
    )
    data = list(collector)
    collector.shutdown()
    return policy, data


def _bytes_per_frame(td) -> float:
    return sum(v.numel() * v.element_size() for v in td.values(True, True)) / td.numel()


@pytest.mark.parametrize("arch", ["dnc", "lstm"])
def test_slim_windows_give_the_loss_and_gradients_of_the_full_ones(arch):
    from torchrl.collectors import Collector

    from memnav_rl.modules import WINDOW_STATE_KEY, WindowStateCollector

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


def test_slim_dnc_frame_holds_the_window_start_state_once():
    """Bytes per frame: the full storage holds the state twice per step; the slim one
    holds it once per window (S / T per frame), the rest of the frame is unchanged."""
    from torchrl.collectors import Collector

    from memnav_rl.modules import WindowStateCollector

    policy, full = _collect_windows("dnc", Collector, windows=1)
    _, slim = _collect_windows("dnc", WindowStateCollector, windows=1)
    state = sum(
        math.prod(spec.shape) for spec in policy.make_tensordict_primer().primers.values(True, True)
    )
    n, w, r, h = 12, 6, 2, 24
    assert state == n * w + n + n * n + n + r * n + n + r * w + 2 * h
    f, s = _bytes_per_frame(full[0]), _bytes_per_frame(slim[0])
    assert f - s == pytest.approx(2 * 4 * state - 4 * math.ceil(state / 5) - 2)  # + int16 step


def test_unpacking_refuses_a_batch_that_is_not_whole_windows():
    from memnav_rl.modules import WindowStateCollector, unpack_window_state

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
