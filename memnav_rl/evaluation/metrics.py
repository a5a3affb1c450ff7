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
- ``scored_steps``: the steps that count toward accuracy: those where the expert had a
  path to the goal (``"expert_reachable"``; :mod:`memnav_rl.evaluation.rollout`). On the
  grid maps of :class:`~memnav_rl.envs.MapSpec` that is every step.
- ``agree_steps``: counted steps whose greedy action equals the expert's label for the
  history the policy itself drove; ``class_accuracy``: ``agree_steps / scored_steps``
  (NaN when no step counted). The table's ``class_acc_pct`` is the mean of these over
  episodes (``accuracy_episodes_pct``) unless ``accuracy="step"`` pools the steps
  (``accuracy_steps_pct``); both are in every row.
- ``astar_ratio``: ``steps / expert_steps`` for successful episodes, NaN otherwise.

:class:`~memnav_rl.evaluation.results.EvalResult` holds the rows and aggregates them per
map type as in Tables III–IV and per obstacle length as in Fig. 5.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import Compose, EnvBase, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from memnav_rl._checks import _int_at_least
from memnav_rl.envs import GridNavEnv, MapSpec
from memnav_rl.evaluation.results import EvalResult, Trajectory
from memnav_rl.evaluation.rollout import REACHABLE_KEY, Rollout, rollout_episodes
from memnav_rl.experts import AStarExpert, ExpertPolicy

__all__ = ["NUM_ACTIONS", "evaluate"]

#: Actions of the grid world: down, right, up, left.
NUM_ACTIONS = 4

# Expert path lengths already measured: (MapSpec, max_steps) -> (steps, success).
_EXPERT_CACHE: dict[tuple[MapSpec, int], tuple[int, bool]] = {}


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


def _rollout_chunk(
    env: TransformedEnv,
    policy: Callable[[TensorDictBase], TensorDictBase],
    max_steps: int,
    bar: Any = None,
) -> tuple[Rollout, list[Trajectory]]:
    """One greedy episode in each env of ``env`` (a fresh reset) and the paths driven."""
    batch = env.batch_size[0]
    positions: list[torch.Tensor] = []
    actions, labels, reachable = [], [], []

    def agree(td: TensorDictBase) -> torch.Tensor:
        return _read_action(td, batch) == td.get("expert_action").reshape(batch)

    def record(td: TensorDictBase, active: torch.Tensor) -> None:
        if not positions:
            positions.append(td.get("position").reshape(batch, 2).clone())
        positions.append(td.get(("next", "position")).reshape(batch, 2).clone())
        actions.append(td.get("action").reshape(batch).clone())
        labels.append(td.get("expert_action").reshape(batch).clone())
        flag = td.get(REACHABLE_KEY, None)
        reachable.append(
            torch.ones_like(active) if flag is None else flag.reshape(batch).bool().clone()
        )
        if bar is not None:
            bar.update(1)

    run = rollout_episodes(env, policy, max_steps, agree=agree, on_step=record, active_only=True)
    pos = torch.stack(positions, 1).cpu().numpy()  # [B, T + 1, 2]
    act = torch.stack(actions, 1).cpu().numpy()  # [B, T]
    lab = torch.stack(labels, 1).cpu().numpy()
    ok = torch.stack(reachable, 1).cpu().numpy()
    n = run.steps
    trajectories = [
        Trajectory(pos[i, : n[i] + 1], act[i, : n[i]], lab[i, : n[i]], ok[i, : n[i]])
        for i in range(batch)
    ]
    return run, trajectories


def _run(
    policy: Callable[[TensorDictBase], TensorDictBase],
    maps: list[MapSpec],
    max_steps: int,
    batch_size: int,
    device: torch.device,
    seed: int,
    progress: bool,
    desc: str,
) -> tuple[Rollout, list[Trajectory], list[tuple[int, bool]]]:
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
    parts, trajectories = [], []
    expert = ExpertPolicy()
    try:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for chunk in chunks:
                env = labelled_env(policy, chunk, max_steps, device, seed)
                try:
                    if any((m, max_steps) not in _EXPERT_CACHE for m in chunk):
                        ref, _ = _rollout_chunk(env, expert, max_steps)
                        for spec, n, ok in zip(chunk, ref.steps, ref.success):
                            _EXPERT_CACHE[(spec, max_steps)] = (int(n), bool(ok))
                    run, paths = _rollout_chunk(env, policy, max_steps, bar)
                    parts.append(run)
                    trajectories += paths
                finally:
                    env.close()
                if bar is not None:
                    bar.n = len(parts) * max_steps
                    bar.refresh()
    finally:
        if bar is not None:
            bar.close()
    return Rollout.concat(parts), trajectories, [_EXPERT_CACHE[(m, max_steps)] for m in maps]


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

    run, trajectories, expert = _run(
        policy, maps, max_steps, batch_size, device, int(seed), progress, label or "evaluate"
    )
    accuracy = run.accuracy()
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
                "scored_steps": int(run.scored_steps[i]),
                "agree_steps": int(run.agree_steps[i]),
                "class_accuracy": float(accuracy[i]),
                "astar_ratio": ratio,
            }
        )
    return EvalResult(episodes, max_steps=max_steps, trajectories=trajectories, label=label)
