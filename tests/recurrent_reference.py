"""Shared drivers for the recurrent-core tests (GRU, transformer, LRU): not part of the package.

Three independent ways to run a recurrent policy over a ``[B, T]`` batch of observations
with episode starts ``"is_init"``: step by step as a collector does (carrying each step's
``("next", *state)`` into the next step's root), one recurrent-mode call, and every episode
on its own from a fresh start (the reference for "episodes end at different times").
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode

OBS = 145


def episode_batch(starts: list[list[int]], steps: int, seed: int = 0, dtype=torch.float32) -> TensorDict:
    """Observations ``[B, steps, 145]`` and ``"is_init"`` set at ``starts[b]`` for row b."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(len(starts), steps, OBS, generator=g, dtype=torch.float64).to(dtype)
    is_init = torch.zeros(len(starts), steps, 1, dtype=torch.bool)
    for b, rows in enumerate(starts):
        is_init[b, rows] = True
    return TensorDict({"observation": obs, "is_init": is_init}, [len(starts), steps])


def run_sequential(policy, data: TensorDict, state: TensorDict | None = None):
    """One call per step; returns (outputs ``[B, T]`` with features/logits, next states ``[B, T]``)."""
    outs, nexts = [], []
    keys = policy.state_keys
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for t in range(data.shape[1]):
            td = data[:, t].select("observation", "is_init").clone()
            if state is not None:
                td.update(state)
            td = policy(td)
            outs.append(td.select("features", "logits"))
            new = TensorDict({k: td.get(("next", *k)) for k in keys}, td.batch_size)
            nexts.append(new)
            state = new
    return torch.stack(outs, 1), torch.stack(nexts, 1)


def run_recurrent(policy, data: TensorDict, state: TensorDict | None = None) -> TensorDict:
    """One recurrent-mode call over the window, from ``state`` (``[B]``) at its first step.

    Without ``state`` the stored state is the primer's zeros at every step.
    """
    td = data.select("observation", "is_init").clone()
    if state is None:
        for key, spec in policy.make_tensordict_primer().primers.items(True, True):
            td.set(key, torch.zeros(*data.shape, *spec.shape, dtype=spec.dtype))
    else:
        td.update(state.unsqueeze(1).expand(*data.shape).clone())
    with set_recurrent_mode(True), set_exploration_type(ExplorationType.DETERMINISTIC):
        return policy(td)


def run_episodes_alone(policy, data: TensorDict) -> torch.Tensor:
    """Features ``[B, T, H]``: each row's episodes, each run alone from a bare start.

    Row b is cut at its ``"is_init"`` flags; every piece runs step by step in a batch of
    one with no state given at its first step (the module's zero start) and nothing
    shared with any other row or episode.
    """
    rows = []
    for b in range(data.shape[0]):
        flags = data["is_init"][b, :, 0].tolist()
        cuts = [t for t, f in enumerate(flags) if f and t > 0] + [data.shape[1]]
        pieces, start = [], 0
        for end in cuts:
            piece = data[b : b + 1, start:end].clone()
            piece["is_init"][:, 0] = True
            out, _ = run_sequential(policy, piece)
            pieces.append(out["features"][0])
            start = end
        rows.append(torch.cat(pieces, 0))
    return torch.stack(rows, 0)


def check_slim_windows(arch, kwargs):
    """WindowStateCollector + unpack_window_state give DAggerLoss the full storage's numbers."""
    from torchrl.collectors import Collector
    from torchrl.envs import TransformedEnv
    from torchrl.envs.utils import ExplorationType

    from memnav_rl.envs import GridNavEnv, map_set
    from memnav_rl.experts import AStarExpert
    from memnav_rl.modules import make_policy, unpack_window_state
    from memnav_rl.objectives import DAggerLoss
    from memnav_rl.trainers import WindowStateCollector

    runs = []
    for cls in (Collector, WindowStateCollector):
        torch.manual_seed(0)
        policy = make_policy(arch, hidden=24, **kwargs)
        env = TransformedEnv(
            GridNavEnv(map_set("train")[:8], batch_size=[4], max_steps=6, seed=0), AStarExpert()
        )
        env.append_transform(policy.make_tensordict_primer())
        torch.manual_seed(1)
        collector = cls(env, policy, frames_per_batch=20, total_frames=60,
                        exploration_type=ExplorationType.RANDOM)
        runs.append((policy, list(collector)))
        collector.shutdown()
    (policy, full), (_, slim) = runs
    assert any(bool(w["is_init"][:, 1:].any()) for w in full), "need resets inside a window"
    loss = DAggerLoss(policy)
    for f, s in zip(full, slim):
        assert torch.equal(f["action"], s["action"])
        assert not set(policy.state_keys) & set(s.keys(True, True))
        results = []
        for batch in (f, s):
            policy.zero_grad(set_to_none=True)
            out = loss(batch.clone())
            out["loss_objective"].backward()
            results.append((out["loss_objective"].detach(), [p.grad.clone() for p in policy.parameters()]))
        (lf, gf), (ls, gs) = results
        torch.testing.assert_close(lf, ls)
        for a, b in zip(gf, gs):
            torch.testing.assert_close(a, b)
        # and the recomputed logits are the collected ones (the policy did not change)
        with set_recurrent_mode(True):
            again = policy(unpack_window_state(s.exclude("logits", "action"), policy))
        torch.testing.assert_close(again["logits"], s["logits"], atol=1e-5, rtol=1e-5)
