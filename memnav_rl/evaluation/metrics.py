"""The paper's three empirical measures (§VII-C): success, classification accuracy, A* ratio.

:func:`evaluate` drives a policy greedily on each map of a test set exactly once, batched
over environments, inside ``TransformedEnv(GridNavEnv, AStarExpert)`` so that every step
of the policy's *own* trajectory carries the expert's label for that history. Per episode:

- ``success``: the goal was reached (terminal reward +1); ``collision``: the robot moved
  into a wall (terminal reward -1); ``truncated``: neither within ``max_steps``.
- ``steps``: actions taken until the episode ended (the terminal action included).
- ``expert_steps``: steps of the expert itself (:class:`~memnav_rl.experts.ExpertPolicy`
  driving) on the same map — the paper's "A*" path, which on a cul-de-sac enters, sees
  the closed end and turns back.
- ``class_accuracy``: share of the policy's steps whose greedy action equals the expert's
  label for the history the policy itself drove.
- ``astar_ratio``: ``steps / expert_steps`` for successful episodes, NaN otherwise.

:class:`~memnav_rl.evaluation.results.EvalResult` holds the rows and aggregates them per
map type as in Tables III–IV and per obstacle length as in Fig. 5.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, EnvBase, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from memnav_rl._checks import _int_at_least
from memnav_rl.envs import GridNavEnv, MapSpec
from memnav_rl.evaluation.results import EvalResult, Trajectory
from memnav_rl.experts import AStarExpert, ExpertPolicy

__all__ = ["NUM_ACTIONS", "evaluate"]

#: Actions of the grid world: down, right, up, left.
NUM_ACTIONS = 4

# Expert path lengths already measured: (MapSpec, max_steps) -> (steps, success).
_EXPERT_CACHE: dict[tuple[MapSpec, int], tuple[int, bool]] = {}


@dataclass
class _Rollout:
    success: np.ndarray
    collision: np.ndarray
    truncated: np.ndarray
    steps: np.ndarray
    agree: np.ndarray
    trajectories: list[Trajectory]


# ---------------------------------------------------------------------------------------
# Rollouts
# ---------------------------------------------------------------------------------------


def _check_maps(maps: object) -> list[MapSpec]:
    if isinstance(maps, (str, bytes)) or not isinstance(maps, Sequence):
        raise TypeError(
            f"maps must be a non-empty sequence of MapSpec (e.g. map_set('interp')), got "
            f"{type(maps).__name__}"
        )
    maps = list(maps)
    if not maps:
        raise ValueError("maps must hold at least one MapSpec, got an empty sequence")
    bad = [i for i, m in enumerate(maps) if not isinstance(m, MapSpec)]
    if bad:
        raise TypeError(
            f"maps must hold MapSpec instances only; item {bad[0]} is {type(maps[bad[0]]).__name__}"
        )
    return maps


def _policy_device(policy: object) -> torch.device | None:
    if isinstance(policy, torch.nn.Module):
        for p in policy.parameters():
            return p.device
    return None


def _check_policy(policy: object) -> None:
    if not callable(policy):
        raise TypeError(
            f"policy must be a TensorDictModule (callable on a TensorDict), got "
            f"{type(policy).__name__}"
        )
    out_keys = getattr(policy, "out_keys", None)
    if out_keys is not None and "action" not in list(out_keys):
        raise ValueError(
            f"policy must write the key 'action' (a [B] int64 action in 0..3); its out_keys "
            f"are {list(out_keys)}"
        )


def labelled_env(
    policy: object, maps: list[MapSpec], max_steps: int, device: torch.device, seed: int
) -> TransformedEnv:
    """``GridNavEnv(maps, sampling="cycle")`` with the expert's labels and the policy's primer.

    One env per map (env i runs ``maps[i]``), ``AStarExpert`` writing ``"expert_action"`` for
    the history actually driven, then ``policy.make_tensordict_primer()`` where it has one.
    Shared by :func:`evaluate` and the VC data set.
    """
    base = GridNavEnv(
        maps,
        batch_size=[len(maps)],
        max_steps=max_steps,
        device=device,
        seed=seed,
        sampling="cycle",
    )
    return _with_expert(base, AStarExpert(), policy)


def _with_expert(base: EnvBase, expert: Any, policy: object) -> TransformedEnv:
    """``base`` with the ``expert`` transform, then the policy's primer (when it has one)."""
    transforms = [expert]
    make_primer = getattr(policy, "make_tensordict_primer", None)
    if callable(make_primer):
        primer = make_primer()
        if primer is not None:
            transforms.append(primer)
    return TransformedEnv(base, Compose(*transforms))


def _missing_in_keys(policy: object, td: TensorDictBase) -> list[Any]:
    in_keys = getattr(policy, "in_keys", None) or []
    present = set(td.keys(include_nested=True, leaves_only=False))
    # A one-element tuple key ("observation",) names the root key "observation".
    flat = [k[0] if isinstance(k, tuple) and len(k) == 1 else k for k in in_keys]
    return [k for k, f in zip(in_keys, flat) if f not in present]


def _read_action(td: TensorDictBase, batch: int) -> torch.Tensor:
    if "action" not in td.keys():
        raise ValueError(
            f"policy did not write 'action' (keys after the call: "
            f"{sorted(str(k) for k in td.keys())})"
        )
    action = td.get("action")
    if action.dtype.is_floating_point or action.dtype == torch.bool or action.numel() != batch:
        raise ValueError(
            f"policy's 'action' must be an integer tensor of shape [{batch}] (one action in "
            f"0..{NUM_ACTIONS - 1} per env), got dtype {action.dtype} and shape "
            f"{tuple(action.shape)}"
        )
    action = action.reshape(batch)
    if bool(((action < 0) | (action >= NUM_ACTIONS)).any()):
        raise ValueError(
            f"policy's 'action' must lie in 0..{NUM_ACTIONS - 1}, got {action.tolist()}"
        )
    if action.dtype != torch.int64:
        action = action.to(torch.int64)
    td.set("action", action)  # the env's action spec: [B] int64
    return action


def _act(
    policy: Callable[[TensorDictBase], TensorDictBase],
    td: TensorDictBase,
    active: torch.Tensor,
    buffers: dict[Any, torch.Tensor],
) -> TensorDictBase:
    """Call the policy on the envs still running only and scatter its outputs to ``[B]``.

    Finished envs are dropped from the policy's batch, so a long tail of a few running
    episodes costs the network a few rows, not the whole batch. Their rows of the outputs
    keep stale values (``buffers`` holds one ``[B, ...]`` tensor per output key, reused
    from step to step); the env ignores them under ``"_step"`` and they are never counted.
    """
    if bool(active.all()):
        return policy(td)
    idx = active.nonzero().squeeze(-1)
    in_keys = getattr(policy, "in_keys", None)
    source = td.select(*in_keys, strict=False) if in_keys else td
    sub = policy(source[idx])
    keys = getattr(policy, "out_keys", None) or list(sub.keys(True, True))
    leaves = []
    for key in keys:
        value = sub.get(key, None)
        if isinstance(value, TensorDictBase):
            leaves += [(_join(key, k), value.get(k)) for k in value.keys(True, True)]
        elif isinstance(value, torch.Tensor):
            leaves.append((key, value))
    batch = td.batch_size[0]
    for key, value in leaves:
        full = buffers.get(key)
        if full is None or full.shape[1:] != value.shape[1:] or full.dtype != value.dtype:
            full = torch.zeros((batch, *value.shape[1:]), dtype=value.dtype, device=value.device)
            buffers[key] = full
        full[idx] = value
        td.set(key, full)
    return td


def _join(prefix: Any, key: Any) -> tuple:
    head = prefix if isinstance(prefix, tuple) else (prefix,)
    return head + (key if isinstance(key, tuple) else (key,))


def _rollout_chunk(
    env: TransformedEnv,
    policy: Callable[[TensorDictBase], TensorDictBase],
    max_steps: int,
    bar: Any = None,
) -> _Rollout:
    """One greedy episode in each env of ``env`` (a fresh reset); all arrays ``[B]``."""
    batch = env.batch_size[0]
    device = env.device
    td = env.reset()
    missing = _missing_in_keys(policy, td)
    if missing:
        raise ValueError(
            f"policy reads keys the evaluation env does not provide: {missing}; "
            f"available: {sorted(str(k) for k in td.keys(True))}"
        )
    active = torch.ones(batch, dtype=torch.bool, device=device)
    success = torch.zeros(batch, dtype=torch.bool, device=device)
    collision = torch.zeros_like(success)
    steps = torch.zeros(batch, dtype=torch.long, device=device)
    agree = torch.zeros_like(steps)
    positions = [td.get("position").reshape(batch, 2).clone()]
    actions, labels = [], []
    buffers: dict[Any, torch.Tensor] = {}
    for _ in range(max_steps):
        td = _act(policy, td, active, buffers)
        action = _read_action(td, batch)
        label = td.get("expert_action").reshape(batch)
        actions.append(action.clone())
        labels.append(label.clone())
        # Only the envs still running step (TorchRL's partial steps): a finished env
        # neither moves nor feeds the expert anything after its episode's end.
        td.set("_step", active.clone())
        td = env.step(td)
        nxt = td.get("next")
        done = nxt.get("done").reshape(batch)
        terminated = nxt.get("terminated").reshape(batch)
        reward = nxt.get("reward").reshape(batch)
        positions.append(nxt.get("position").reshape(batch, 2).clone())
        steps += active.long()
        agree += (active & (action == label)).long()
        ended = active & done
        success |= ended & terminated & (reward > 0)
        collision |= ended & terminated & (reward < 0)
        active = active & ~done
        if bar is not None:
            bar.update(1)
        if not bool(active.any()):
            break
        td = step_mdp(td, exclude_done=False)
    truncated = ~(success | collision)
    steps_np = steps.cpu().numpy()
    pos = torch.stack(positions, 1).cpu().numpy()  # [B, T + 1, 2]
    act = torch.stack(actions, 1).cpu().numpy()  # [B, T]
    lab = torch.stack(labels, 1).cpu().numpy()
    trajectories = [
        Trajectory(pos[i, : steps_np[i] + 1], act[i, : steps_np[i]], lab[i, : steps_np[i]])
        for i in range(batch)
    ]
    return _Rollout(
        success=success.cpu().numpy(),
        collision=collision.cpu().numpy(),
        truncated=truncated.cpu().numpy(),
        steps=steps_np,
        agree=agree.cpu().numpy(),
        trajectories=trajectories,
    )


def _concat(parts: list[_Rollout]) -> _Rollout:
    return _Rollout(
        success=np.concatenate([p.success for p in parts]),
        collision=np.concatenate([p.collision for p in parts]),
        truncated=np.concatenate([p.truncated for p in parts]),
        steps=np.concatenate([p.steps for p in parts]),
        agree=np.concatenate([p.agree for p in parts]),
        trajectories=[t for p in parts for t in p.trajectories],
    )


def _run(
    policy: Callable[[TensorDictBase], TensorDictBase],
    maps: list[MapSpec],
    max_steps: int,
    batch_size: int,
    device: torch.device,
    seed: int,
    progress: bool,
    desc: str,
) -> tuple[_Rollout, list[tuple[int, bool]]]:
    """The policy's rollouts and the expert's ``(steps, success)`` on every map.

    Each chunk of ``batch_size`` maps gets one env (one env per map, ``sampling="cycle"``,
    so every reset gives env ``i`` the chunk's map ``i``); the expert drives it first on
    the maps not yet in the cache, then the policy.
    """
    chunks = [maps[s : s + batch_size] for s in range(0, len(maps), batch_size)]
    bar = None
    if progress:
        try:
            from tqdm.auto import tqdm
        except ImportError as err:  # tqdm is an optional (recipes) dependency
            raise ValueError("progress=True needs tqdm (pip install memnav_rl[recipes])") from err
        bar = tqdm(total=len(chunks) * max_steps, desc=desc, unit="step", leave=False)
    parts = []
    expert = ExpertPolicy()
    try:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for chunk in chunks:
                env = labelled_env(policy, chunk, max_steps, device, seed)
                try:
                    if any((m, max_steps) not in _EXPERT_CACHE for m in chunk):
                        ref = _rollout_chunk(env, expert, max_steps)
                        for spec, n, ok in zip(chunk, ref.steps, ref.success):
                            _EXPERT_CACHE[(spec, max_steps)] = (int(n), bool(ok))
                    parts.append(_rollout_chunk(env, policy, max_steps, bar))
                finally:
                    env.close()
                if bar is not None:
                    bar.n = len(parts) * max_steps
                    bar.refresh()
    finally:
        if bar is not None:
            bar.close()
    return _concat(parts), [_EXPERT_CACHE[(m, max_steps)] for m in maps]


def evaluate(
    policy: Callable[[TensorDictBase], TensorDictBase],
    maps: Sequence[MapSpec],
    max_steps: int,
    batch_size: int | None = None,
    device: torch.device | str | None = None,
    seed: int = 0,
    progress: bool = False,
    label: str | None = None,
) -> EvalResult:
    """Run the greedy policy once on every map and score it against the expert.

    Args:
        policy: a TensorDictModule reading ``"observation"`` (and its recurrent keys,
            primed from ``policy.make_tensordict_primer()`` when it has one) and writing
            ``"action"`` ``[B]`` int64; run under ``ExplorationType.DETERMINISTIC``.
        maps: the test maps (e.g. :func:`~memnav_rl.evaluation.eval_sets.interpolation_set`'s).
        max_steps: step limit per episode (200 interpolation, 500 extrapolation).
        batch_size: envs run together; ``None`` runs all maps at once. More maps than
            envs run in consecutive chunks.
        device: where the env runs; default: the policy's parameter device, else CPU.
        seed: env seed.
        progress: show a tqdm bar over steps.
        label: stored on the result (used by tables and plots).

    Returns:
        An :class:`EvalResult` with one row per map, in the order of ``maps``.

    >>> from memnav_rl.envs import MapSpec
    >>> from memnav_rl.experts import ExpertPolicy
    >>> maps = [MapSpec("parallel_walls", 3, 0), MapSpec("cul_de_sac", 3, 90)]
    >>> result = evaluate(ExpertPolicy(), maps, max_steps=200)
    >>> [(e["kind"], e["success"], e["class_accuracy"], e["astar_ratio"]) for e in result.episodes]
    [('parallel_walls', True, 1.0, 1.0), ('cul_de_sac', True, 1.0, 1.0)]
    """
    _check_policy(policy)
    maps = _check_maps(maps)
    max_steps = _int_at_least("max_steps", max_steps)
    batch_size = _int_at_least("batch_size", batch_size, allow_none=True) or len(maps)
    batch_size = min(batch_size, len(maps))
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an int, got {seed!r}")
    if device is None:
        device = _policy_device(policy) or torch.device("cpu")
    device = torch.device(device)

    run, expert = _run(
        policy, maps, max_steps, batch_size, device, int(seed), progress, label or "evaluate"
    )
    episodes = []
    for i, spec in enumerate(maps):
        steps = int(run.steps[i])
        expert_steps, expert_ok = expert[i]
        success = bool(run.success[i])
        ratio = steps / expert_steps if success and expert_ok else math.nan
        episodes.append(
            {
                "index": i,
                "kind": spec.kind,
                "length": spec.length,
                "orientation": spec.orientation,
                "width": spec.width,
                "success": success,
                "collision": bool(run.collision[i]),
                "truncated": bool(run.truncated[i]),
                "steps": steps,
                "expert_steps": expert_steps,
                "expert_success": expert_ok,
                "agree_steps": int(run.agree[i]),
                "class_accuracy": int(run.agree[i]) / steps if steps else math.nan,
                "astar_ratio": ratio,
            }
        )
    return EvalResult(episodes, max_steps=max_steps, trajectories=run.trajectories, label=label)
