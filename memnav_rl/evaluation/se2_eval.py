"""Evaluation of a policy on the SE(2) robot (beyond the paper): success, collisions, path and time.

The SE(2) counterpart of :func:`~memnav_rl.evaluation.evaluate`. :func:`evaluate_se2`
drives a policy greedily (TorchRL's ``DETERMINISTIC`` exploration: the argmax primitive, or
the mean ``(v, ω)``) once on every map of a test set, inside
``TransformedEnv(SE2NavEnv(maps, sampling="cycle"), SE2Expert())``, so that every step of
the policy's own trajectory carries the expert's label for that history. The test sets
are the grid env's (:func:`se2_eval_set`: the same ``MapSpec``\\ s as
:func:`~memnav_rl.evaluation.eval_set`) with step limits that fit the SE(2) expert's
episodes (:data:`SE2_MAX_STEPS`). Per episode:

- ``success``: the goal was reached (terminal reward +1); ``collision``: the disc touched
  an occupied cell (terminal reward −1); ``truncated``: neither within ``max_steps``.
- ``steps``: actions until the episode ended; ``time_to_goal``: ``steps · dt`` seconds for
  a successful episode (NaN otherwise).
- ``path_length``: metres along the polyline through the robot's poses, one vertex per
  step (each chord is within ``1 − sinc(ω dt / 2)`` of its arc: under 2.6 % for a 45° step).
- ``expert_path_length``, ``expert_steps``, ``expert_success``: the same for the expert
  itself (:class:`~memnav_rl.experts.SE2ExpertPolicy`) on the same map.
- ``path_ratio``: ``path_length / expert_path_length`` when both succeed (NaN
  otherwise), the SE(2) reading of the paper's A* ratio.
- ``scored_steps``: the steps that count toward agreement: those where the expert had a
  path (``"expert_reachable"``; the rule of :mod:`memnav_rl.evaluation.rollout`).
- ``agree_steps``, ``agreement``: the counted steps whose action matches the expert's
  label for that history (the same primitive, or, for continuous actions, ``(v, ω)``
  within ``tolerance`` in both components), and their share of ``scored_steps`` (NaN
  when none counted). ``action_error``: the mean ``|a − a_expert|`` over the counted
  steps and the components (continuous only; NaN for primitives).
- ``cycle`` (primitives only; absent for continuous actions): the episode ends in a
  two-step cycle (:func:`ends_in_two_step_cycle`): it timed out without collision, its
  last :data:`TWO_STEP_CYCLE_STEPS` primitives alternating between two.

Each episode's poses, actions, labels and the expert's map at its end are kept on the
result as an :class:`SE2Trajectory` (``result.trajectories``, for pictures; not written to
JSON). :class:`SE2EvalResult` aggregates the episodes per map type (as Tables III–IV) and per
obstacle length (as Fig. 5). :class:`SE2Validation` is the cheap version used during
training (no expert reference run): success and agreement on fixed maps.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from memnav_rl._checks import _fmt, _int_at_least, _nanmean
from memnav_rl.envs import MapSpec, SE2NavEnv, map_set
from memnav_rl.evaluation.confidence import wilson_interval
from memnav_rl.evaluation.eval_sets import EVAL_SET_NAMES, EvalSet
from memnav_rl.evaluation.metrics import _check_maps, _with_expert
from memnav_rl.evaluation.rollout import REACHABLE_KEY, Rollout, accuracy_steps, rollout_episodes
from memnav_rl.experts import SE2Expert, SE2ExpertPolicy

__all__ = [
    "EXPLORATIONS",
    "SE2_MAX_STEPS",
    "TWO_STEP_CYCLE_STEPS",
    "SE2EvalResult",
    "SE2Trajectory",
    "SE2Validation",
    "ends_in_two_step_cycle",
    "evaluate_se2",
    "se2_eval_set",
    "se2_labelled_env",
]

#: Step limits of the SE(2) test sets. The expert's longest episodes take 125 steps on
#: interp and 730 on extrap (docs/se2.md): about 3 and 2 times the grid limits of 200 and
#: 500 leave the same kind of slack.
SE2_MAX_STEPS: dict[str, int] = {"interp": 400, "extrap": 1500}
#: Default tolerance of the continuous agreement, in m/s and rad/s.
AGREEMENT_TOLERANCE = 0.1

_ACTIONS = ("primitives", "continuous")
# How the policy acts in evaluation: its mode ("greedy": the argmax primitive, or the mean
# (v, w)) or a draw from its distribution ("sampled", seeded).
EXPLORATIONS = ("greedy", "sampled")
_EXPLORATION_TYPES = {"greedy": ExplorationType.DETERMINISTIC, "sampled": ExplorationType.RANDOM}
_LABEL_KEYS = {"primitives": "expert_primitive", "continuous": "expert_action"}
# Expert reference runs already made: (map, max_steps, action, env kwargs, env seed) ->
# (steps, ok, path). The seed is part of the key: with random start headings it sets the
# start, and so the expert's run.
_EXPERT_CACHE: dict[tuple, tuple[int, bool, float]] = {}


def se2_eval_set(name: str, seed: int = 0) -> EvalSet:
    """A grid test set's maps (``"interp"``, ``"extrap"``) with the SE(2) step limit.

    >>> s = se2_eval_set("interp")
    >>> len(s), s.max_steps
    (100, 400)
    """
    if name not in EVAL_SET_NAMES:
        raise ValueError(f"se2 eval set name must be one of {EVAL_SET_NAMES}, got {name!r}")
    return EvalSet(name, tuple(map_set(name, seed)), SE2_MAX_STEPS[name], int(seed))


def _check_action(action: object) -> str:
    if action not in _ACTIONS:
        raise ValueError(f"action must be one of {_ACTIONS}, got {action!r}")
    return str(action)


#: The steps over which :func:`ends_in_two_step_cycle` asks for an A-B-A-B... alternation:
#: 20 steps, 10 s at the default ``dt``, ten periods. The SE(2) experts' own alternations
#: are short: driving every train and interp map once with primitives, started facing the
#: goal, the longest A-B-A-B... run is 4 steps for ``SE2Expert`` and 6 for
#: ``SE2LatticeExpert``. A policy still alternating after 20 steps, at the step limit, is
#: locked in, not steering. A greedy policy whose state repeats after two steps never
#: leaves such a cycle, so its episode alternates up to the step limit and is counted with
#: any window shorter than that.
TWO_STEP_CYCLE_STEPS = 20


def ends_in_two_step_cycle(
    actions: Sequence[int] | np.ndarray, truncated: bool, steps: int = TWO_STEP_CYCLE_STEPS
) -> bool:
    """Whether an episode of primitives ends in a two-step cycle.

    It does when it timed out (``truncated``: neither goal nor collision within the step
    limit) and its last ``steps`` primitives alternate between two different ones,
    ``A, B, A, B, ...`` with ``A != B``: the greedy turn-left / turn-right lock of
    docs/se2.md. One primitive repeated (period 1) and longer periods are not two-step
    cycles; an episode with fewer than ``steps`` actions, one that ended at the goal or in
    a collision, is not one either.

    Args:
        actions: ``[T]`` the episode's primitive indices, in order.
        truncated: the episode reached the step limit without goal or collision.
        steps: how many final steps must alternate (>= 2; :data:`TWO_STEP_CYCLE_STEPS`).

    >>> ends_in_two_step_cycle([0, 0, 5, 6, 5, 6], truncated=True, steps=4)
    True
    >>> ends_in_two_step_cycle([5, 6, 5, 6, 0, 0], truncated=True, steps=4)
    False
    >>> ends_in_two_step_cycle([0, 0, 5, 6, 5, 6], truncated=False, steps=4)
    False
    """
    steps = _int_at_least("steps", steps, 2)
    seq = np.asarray(actions)
    if seq.ndim != 1 or (seq.size and not np.issubdtype(seq.dtype, np.integer)):
        raise ValueError(
            f"actions must be a 1-d sequence of primitive indices, got dtype {seq.dtype} "
            f"and shape {seq.shape}"
        )
    if not bool(truncated) or seq.size < steps:
        return False
    tail = seq[-steps:]
    return bool(tail[0] != tail[1] and (tail[2:] == tail[:-2]).all())


@dataclass
class SE2Trajectory:
    """What one SE(2) episode drove and saw, for pictures.

    Attributes:
        poses: ``[T + 1, 3]`` float64 ``(x, y, θ)`` (metres, radians), the start first; a
            colliding last step leaves the pose where it was, as the env does.
        actions: ``[T]`` int64 primitives, or ``[T, 2]`` float ``(v, ω)``.
        expert_actions: the expert's labels for the same history, shaped as ``actions``.
        known: ``[H, W]`` uint8, the expert's occupancy grid of the map at the episode's
            end (0 unknown, 1 free, 2 occupied; :attr:`SE2Expert.occupancy`), i.e. every
            cell the lidar had shown so far.
    """

    poses: np.ndarray
    actions: np.ndarray
    expert_actions: np.ndarray
    known: np.ndarray


def se2_labelled_env(
    maps: Sequence[MapSpec],
    action: str = "primitives",
    max_steps: int = 400,
    policy: object = None,
    seed: int = 0,
    env_kwargs: Mapping[str, Any] | None = None,
) -> TransformedEnv:
    """One env per map (env ``i`` runs ``maps[i]``), the SE(2) expert's labels and the
    policy's primer (``policy.make_tensordict_primer()``, when it has one)."""
    base = SE2NavEnv(
        list(maps), batch_size=[len(maps)], max_steps=max_steps, seed=seed, sampling="cycle",
        action=action, **dict(env_kwargs or {}),
    )
    return _with_expert(base, SE2Expert(), policy)


@dataclass
class _Run:
    """A :class:`~memnav_rl.evaluation.rollout.Rollout` with the SE(2) extras, arrays ``[B]``."""

    counts: Rollout
    abs_error: np.ndarray  # sum over counted steps of the mean |a - a_expert| (continuous)
    path: np.ndarray  # metres driven
    trajectories: list[SE2Trajectory] = field(default_factory=list)  # when _rollout is given the maps


def _expert_of(env: TransformedEnv) -> SE2Expert:
    """The :class:`SE2Expert` among ``env``'s transforms (:func:`se2_labelled_env`)."""
    found = [t for t in env.transform.modules() if isinstance(t, SE2Expert)]
    if not found:
        raise ValueError("the env has no SE2Expert transform (build it with se2_labelled_env)")
    return found[0]


def _rollout(
    env: TransformedEnv,
    policy: Callable[[TensorDictBase], TensorDictBase],
    action: str,
    max_steps: int,
    tolerance: float,
    maps: Sequence[MapSpec] | None = None,
) -> _Run:
    """The first episode of every env of ``env``, scored against ``action``'s label; with
    ``maps`` (env ``i`` runs ``maps[i]``), each episode's :class:`SE2Trajectory` too."""
    batch = env.batch_size[0]
    label_key = _LABEL_KEYS[action]
    abs_error = torch.zeros(batch, dtype=torch.float64)
    path = torch.zeros(batch, dtype=torch.float64)
    poses: list[torch.Tensor] = []
    actions: list[torch.Tensor] = []
    labels: list[torch.Tensor] = []

    def agree(td: TensorDictBase) -> torch.Tensor:
        act = td.get("action", None)
        if act is None:
            raise ValueError(f"policy did not write 'action' (keys: {sorted(map(str, td.keys()))})")
        label = td.get(label_key)
        if action == "primitives":
            if act.shape != (batch,) or act.dtype.is_floating_point:
                raise ValueError(
                    f"with action='primitives' the policy's 'action' must be [{batch}] int64, "
                    f"got {act.dtype} {tuple(act.shape)}"
                )
            act = act.long()
            match = act == label
        else:
            if act.shape != (batch, 2) or not act.dtype.is_floating_point:
                raise ValueError(
                    f"with action='continuous' the policy's 'action' must be [{batch}, 2] float, "
                    f"got {act.dtype} {tuple(act.shape)}"
                )
            match = ((act.detach().double() - label.double()).abs() <= tolerance).all(-1)
        td.set("action", act.detach())
        return match

    def record(td: TensorDictBase, active: torch.Tensor) -> None:
        xy = td.get("pose")[:, :2].double()
        new_xy = td.get(("next", "pose"))[:, :2].double()
        path.add_(torch.where(active, torch.linalg.vector_norm(new_xy - xy, dim=-1), 0.0))
        if maps is not None:
            if not poses:
                poses.append(td.get("pose").double().clone())
            poses.append(td.get(("next", "pose")).double().clone())
            actions.append(td.get("action").clone())
            labels.append(td.get(label_key).clone())
        if action == "continuous":
            # the action error follows the accuracy rule: counted steps only
            flag = td.get(REACHABLE_KEY, None)
            counted = active if flag is None else active & flag.reshape(batch).bool()
            diff = (td.get("action").double() - td.get(label_key).double()).abs()
            abs_error.add_(torch.where(counted, diff.mean(-1), 0.0))

    counts = rollout_episodes(env, policy, max_steps, agree=agree, on_step=record)
    trajectories = []
    if maps is not None:
        # Finished envs no longer step (partial steps), so the expert's map of each env is
        # the one at its episode's end.
        known = _expert_of(env).occupancy.numpy()
        pose = torch.stack(poses, 1).numpy()  # [B, T + 1, 3]
        act, lab = torch.stack(actions, 1).numpy(), torch.stack(labels, 1).numpy()
        for i, spec in enumerate(maps):
            n = int(counts.steps[i])
            h, w = spec.shape  # env i's map lies at the top-left of the canvas
            trajectories.append(SE2Trajectory(pose[i, : n + 1], act[i, :n], lab[i, :n],
                                              known[i, :h, :w].copy()))
    return _Run(counts, abs_error.numpy(), path.numpy(), trajectories)


def _freeze(kwargs: Mapping[str, Any] | None) -> tuple:
    return tuple(sorted((k, repr(v)) for k, v in dict(kwargs or {}).items()))


class SE2Validation:
    """Greedy success rate and agreement with the SE(2) expert on fixed maps.

    The ``validator`` of :class:`~memnav_rl.trainers.AsyncDAgger` for ``SE2NavEnv``: each
    map is driven once; the accuracy is the agreement of :func:`evaluate_se2` (same
    primitive, or ``(v, ω)`` within ``tolerance``) over the steps that count (the expert
    had a path; :mod:`memnav_rl.evaluation.rollout`).

    Returns ``{"success", "accuracy", "accuracy_steps", "accuracy_episodes", "collision",
    "episodes"}`` (fractions, and a count): ``"accuracy_steps"`` pools the counted steps
    of all maps, ``"accuracy_episodes"`` is the mean of the per-map accuracies, and
    ``"accuracy"`` (what the trainer ranks checkpoints by) is ``"accuracy_steps"``, or 0.0
    where no step counted.

    >>> from memnav_rl.experts import SE2ExpertPolicy
    >>> val = SE2Validation([MapSpec("cul_de_sac", 4, 0)], action="primitives", max_steps=200)
    >>> val(SE2ExpertPolicy("primitives"))
    {'success': 1.0, 'accuracy': 1.0, 'accuracy_steps': 1.0, 'accuracy_episodes': 1.0, 'collision': 0.0, 'episodes': 1.0}
    """

    def __init__(
        self,
        maps: Sequence[MapSpec],
        action: str = "primitives",
        max_steps: int = 400,
        env_kwargs: Mapping[str, Any] | None = None,
        tolerance: float = AGREEMENT_TOLERANCE,
        seed: int = 0,
    ) -> None:
        self.maps = _check_maps(maps)
        self.action = _check_action(action)
        self.max_steps = _int_at_least("max_steps", max_steps)
        self.env_kwargs = dict(env_kwargs or {})
        self.tolerance = float(tolerance)
        self.seed = int(seed)

    def __call__(self, policy: Callable[[TensorDictBase], TensorDictBase]) -> dict[str, float]:
        env = se2_labelled_env(self.maps, self.action, self.max_steps, policy, self.seed,
                               self.env_kwargs)
        was_training = getattr(policy, "training", None)
        if isinstance(policy, torch.nn.Module):
            policy.eval()
        try:
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                run = _rollout(env, policy, self.action, self.max_steps, self.tolerance)
        finally:
            env.close()
            if isinstance(policy, torch.nn.Module) and was_training is not None:
                policy.train(was_training)
        return {
            **run.counts.scores(),
            "collision": float(run.counts.collision.mean()),
            "episodes": float(len(self.maps)),
        }


def evaluate_se2(
    policy: Callable[[TensorDictBase], TensorDictBase],
    maps: Sequence[MapSpec],
    max_steps: int,
    *,
    action: str = "primitives",
    env_kwargs: Mapping[str, Any] | None = None,
    batch_size: int | None = None,
    tolerance: float = AGREEMENT_TOLERANCE,
    seed: int = 0,
    label: str | None = None,
    exploration: str = "greedy",
    sample_seed: int = 0,
) -> SE2EvalResult:
    """Run the policy once on every map and score it against the SE(2) expert.

    Args:
        policy: a TensorDictModule reading ``"observation"`` ``[B, 146]`` (and its
            recurrent keys, primed from ``policy.make_tensordict_primer()``) and writing
            ``"action"``: ``[B]`` int64 primitives or ``[B, 2]`` float ``(v, ω)``.
        maps: the test maps (e.g. ``se2_eval_set("interp").maps``).
        max_steps: step limit per episode (:data:`SE2_MAX_STEPS`).

    Keyword Args:
        action: the env's action interface, ``"primitives"`` or ``"continuous"``.
        env_kwargs: further ``SE2NavEnv`` arguments (``dt``, ``v_max``, ``robot_radius``...).
        batch_size: envs run together (default: all maps at once).
        tolerance: continuous agreement tolerance, m/s and rad/s.
        seed: env seed.
        label: stored on the result.
        exploration: one of :data:`EXPLORATIONS`. ``"greedy"`` (default) acts with the
            policy's mode. ``"sampled"`` draws each action from the policy's distribution,
            as the DAgger workers do: a greedy primitive policy can lock into a two-step
            cycle (turn left, turn right) that a draw breaks. Stored in ``extra``.
        sample_seed: ``"sampled"`` only: the seed of the draws (torch's global generator
            is forked, so the caller's stream is left as it was).

    Returns:
        An :class:`SE2EvalResult`, one row per map in the order of ``maps``.

    >>> from memnav_rl.experts import SE2ExpertPolicy
    >>> maps = [MapSpec("cul_de_sac", 3, 0), MapSpec("parallel_walls", 3, 90)]
    >>> r = evaluate_se2(SE2ExpertPolicy("continuous"), maps, 200, action="continuous")
    >>> [(e["success"], e["path_ratio"], e["agreement"]) for e in r.episodes]
    [(True, 1.0, 1.0), (True, 1.0, 1.0)]
    """
    if not callable(policy):
        raise TypeError(f"policy must be callable on a TensorDict, got {type(policy).__name__}")
    action = _check_action(action)
    maps = _check_maps(maps)
    max_steps = _int_at_least("max_steps", max_steps)
    batch_size = len(maps) if batch_size is None else _int_at_least("batch_size", batch_size)
    if exploration not in EXPLORATIONS:
        raise ValueError(f"exploration must be one of {EXPLORATIONS}, got {exploration!r}")
    sample_seed, seed = int(sample_seed), int(seed)
    env_kwargs = dict(env_kwargs or {})
    dt = float(env_kwargs.get("dt", 0.5))
    frozen = _freeze(env_kwargs)
    parts: list[_Run] = []
    was_training = policy.training if isinstance(policy, torch.nn.Module) else None
    if was_training is not None:
        policy.eval()
    try:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for start in range(0, len(maps), batch_size):
                chunk = maps[start : start + batch_size]
                keys = [(m, max_steps, action, frozen, seed) for m in chunk]
                if any(k not in _EXPERT_CACHE for k in keys):
                    env = se2_labelled_env(chunk, action, max_steps, None, seed, env_kwargs)
                    try:
                        ref = _rollout(env, SE2ExpertPolicy(action), action, max_steps, tolerance)
                    finally:
                        env.close()
                    for k, n, ok, length in zip(
                        keys, ref.counts.steps, ref.counts.success, ref.path
                    ):
                        _EXPERT_CACHE[k] = (int(n), bool(ok), float(length))
                env = se2_labelled_env(chunk, action, max_steps, policy, seed, env_kwargs)
                try:
                    with torch.random.fork_rng(devices=[]), set_exploration_type(
                        _EXPLORATION_TYPES[exploration]
                    ):
                        torch.manual_seed(sample_seed + start)
                        parts.append(_rollout(env, policy, action, max_steps, tolerance, chunk))
                finally:
                    env.close()
    finally:
        if was_training is not None:
            policy.train(was_training)
    run = Rollout.concat([p.counts for p in parts])
    path = np.concatenate([p.path for p in parts])
    abs_error = np.concatenate([p.abs_error for p in parts])
    trajectories = [t for p in parts for t in p.trajectories]
    agreement = run.accuracy()
    episodes = []
    for i, spec in enumerate(maps):
        steps = int(run.steps[i])
        expert_steps, expert_ok, expert_path = _EXPERT_CACHE[(spec, max_steps, action, frozen, seed)]
        success, collision = bool(run.success[i]), bool(run.collision[i])
        # continuous actions have no primitives to alternate: no "cycle" field
        cycle = {} if action == "continuous" else {
            "cycle": ends_in_two_step_cycle(trajectories[i].actions, not (success or collision))
        }
        episodes.append(
            {
                "index": i,
                "kind": spec.kind,
                "length": spec.length,
                "orientation": spec.orientation,
                "success": success,
                "collision": collision,
                "truncated": not (success or collision),
                "steps": steps,
                "time_to_goal": steps * dt if success else math.nan,
                "path_length": float(path[i]),
                "expert_steps": expert_steps,
                "expert_success": expert_ok,
                "expert_path_length": expert_path,
                "path_ratio": float(path[i]) / expert_path
                if success and expert_ok and expert_path > 0
                else math.nan,
                "scored_steps": int(run.scored_steps[i]),
                "agree_steps": int(run.agree_steps[i]),
                "agreement": float(agreement[i]),
                "action_error": float(abs_error[i]) / int(run.scored_steps[i])
                if action == "continuous" and run.scored_steps[i]
                else math.nan,
                **cycle,
            }
        )
    extra = {"exploration": exploration}
    if exploration == "sampled":
        extra["sample_seed"] = sample_seed
    return SE2EvalResult(episodes, max_steps=max_steps, action=action, dt=dt, label=label,
                         extra=extra, trajectories=trajectories)


def _pooled_agreement(rows: list[dict[str, Any]]) -> float:
    """``accuracy_steps`` of the rows; rows read from older JSON lack the counts and are
    rebuilt from ``agreement`` and ``steps`` (NaN where a row has neither)."""
    agree, scored = [], []
    for r in rows:
        if "scored_steps" in r:
            agree.append(r["agree_steps"])
            scored.append(r["scored_steps"])
        elif "steps" in r and not math.isnan(r["agreement"]):
            agree.append(r["agreement"] * r["steps"])
            scored.append(r["steps"])
        else:
            return math.nan
    return accuracy_steps(agree, scored)


def _summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    n = len(rows)
    wins = sum(r["success"] for r in rows)
    low, high = wilson_interval(wins, n) if n else (math.nan, math.nan)
    return {
        "episodes": n,
        "success": wins / n if n else math.nan,
        "success_ci": (low, high),
        "collision": sum(r["collision"] for r in rows) / n if n else math.nan,
        "truncated": sum(r["truncated"] for r in rows) / n if n else math.nan,
        "path_ratio": _nanmean([r["path_ratio"] for r in rows]),
        "time_to_goal": _nanmean([r["time_to_goal"] for r in rows]),
        "agreement": _nanmean([r["agreement"] for r in rows]),
        "agreement_steps": _pooled_agreement(rows),
        "action_error": _nanmean([r["action_error"] for r in rows]),
        "cycle": _cycle_share(rows),
    }


def _cycle_share(rows: list[dict[str, Any]]) -> float:
    """The share of ``rows`` that end in a two-step cycle; NaN unless every row says
    (continuous actions, and JSON written before the field, have no ``"cycle"``)."""
    flags = [r.get("cycle") for r in rows]
    if not flags or any(not isinstance(f, (bool, np.bool_)) for f in flags):
        return math.nan
    return sum(bool(f) for f in flags) / len(flags)


_KIND_NAMES = {"parallel_walls": "Parallel Walls", "cul_de_sac": "Cul-de-sac"}


@dataclass
class SE2EvalResult:
    """The episodes of one :func:`evaluate_se2` run and their aggregates.

    Attributes:
        episodes: one dict per map (module doc for the fields).
        max_steps: the step limit used.
        action: ``"primitives"`` or ``"continuous"``.
        dt: seconds per step (for ``time_to_goal``).
        label: free text (the arch), used in tables.

    Aggregates (:meth:`summary`, :meth:`table`, :meth:`by_length`) give ``success``,
    ``collision`` and ``truncated`` as fractions of episodes (``success_ci``: the 95 %
    Wilson interval), ``path_ratio`` and ``time_to_goal`` (seconds) as means over the
    successful episodes, ``agreement`` and ``action_error`` as means over episodes
    (``accuracy_episodes``), ``agreement_steps``: the counted steps of all episodes
    pooled (``accuracy_steps``), and ``cycle``: the share of episodes ending in a two-step
    cycle (:func:`ends_in_two_step_cycle`; NaN where a row has no ``"cycle"``: continuous
    actions, or JSON written before the field).

    ``trajectories`` holds one :class:`SE2Trajectory` per episode when the result comes
    from :func:`evaluate_se2`; it is empty when read back from JSON.
    """

    episodes: list[dict[str, Any]]
    max_steps: int
    action: str
    dt: float = 0.5
    label: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    trajectories: list[SE2Trajectory] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.episodes)

    def summary(self, kind: str | None = None) -> dict[str, Any]:
        """The aggregates over every episode (or those of one map ``kind``)."""
        rows = [e for e in self.episodes if kind is None or e["kind"] == kind]
        return _summary(rows)

    def table(self) -> list[dict[str, Any]]:
        """One row per map kind present, then ``"all"`` (``{"kind": ..., **summary}``)."""
        kinds = [k for k in _KIND_NAMES if any(e["kind"] == k for e in self.episodes)]
        return [{"kind": k, **self.summary(k)} for k in kinds] + [
            {"kind": "all", **self.summary()}
        ]

    def by_length(self, kind: str | None = None) -> list[dict[str, Any]]:
        """One row per obstacle length (ascending): ``{"length": L, **summary}``."""
        rows = [e for e in self.episodes if kind is None or e["kind"] == kind]
        lengths = sorted({e["length"] for e in rows})
        return [{"length": n, **_summary([e for e in rows if e["length"] == n])} for n in lengths]

    def to_markdown(self) -> str:
        """The per-kind table as Markdown: success (with its Wilson interval), collision
        and time-out rates, path ratio, time to goal and agreement (:meth:`table`)."""
        head = ("| Map type | Episodes | Success % | Collision % | Time-out % | Path ratio | "
                "Time to goal (s) | Agreement, mean of episodes % |")
        lines = [head, "|---|---|---|---|---|---|---|---|"]
        for row in self.table():
            name = _KIND_NAMES.get(row["kind"], "All")
            lo, hi = row["success_ci"]
            lines.append(
                f"| {name} | {row['episodes']} | {100 * row['success']:.1f} "
                f"[{100 * lo:.0f}, {100 * hi:.0f}] | {100 * row['collision']:.1f} | "
                f"{100 * row['truncated']:.1f} | {_fmt(row['path_ratio'], 3)} | "
                f"{_fmt(row['time_to_goal'], 1)} | {_fmt(100 * row['agreement'], 1)} |"
            )
        return "\n".join(lines)

    def to_json(self, path: str | os.PathLike) -> Path:
        """Write the episodes and settings as JSON (NaN as ``null``); returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)

        def clean(v: Any) -> Any:
            if isinstance(v, float) and math.isnan(v):
                return None
            if isinstance(v, (np.bool_, np.integer, np.floating)):
                return v.item()
            return v

        data = {
            "max_steps": self.max_steps,
            "action": self.action,
            "dt": self.dt,
            "label": self.label,
            "extra": self.extra,
            "episodes": [{k: clean(v) for k, v in e.items()} for e in self.episodes],
        }
        path.write_text(json.dumps(data, indent=1))
        return path

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> SE2EvalResult:
        """Read a result written by :meth:`to_json`."""
        data = json.loads(Path(path).read_text())
        episodes = [
            {k: (math.nan if v is None else v) for k, v in e.items()} for e in data["episodes"]
        ]
        return cls(episodes, data["max_steps"], data["action"], data["dt"], data["label"],
                   data.get("extra") or {})


