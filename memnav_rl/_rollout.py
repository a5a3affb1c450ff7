"""The greedy rollout primitive: the first episode of every env of a batch, and its accuracy.

One masked episode loop under training-time validation
(:class:`~memnav_rl.trainers.GreedyValidation`), the test-set metrics
(:func:`~memnav_rl.evaluation.evaluate`) and the SE(2) evaluation
(:func:`~memnav_rl.evaluation.evaluate_se2`, :class:`~memnav_rl.evaluation.SE2Validation`).
Its public home is :mod:`memnav_rl.evaluation.rollout`, which re-exports it.

Why this module sits at the package root. The wings import one way (env -> expert ->
policy -> DAgger -> evaluation). Validation runs inside the trainer, so a primitive under
``memnav_rl.evaluation`` would make ``trainers`` import a wing to its right. This module
imports only torch, tensordict and TorchRL and no memnav_rl wing, so ``trainers`` and
``evaluation`` both import it without an arrow running back up the chain.

The loop. ``env.reset()``, then up to ``max_steps`` times: the policy acts (on every env,
or with ``active_only`` on the running envs only), and only the running envs step
(TorchRL's partial steps, ``"_step"``): an env whose episode ended neither moves nor
feeds its expert anything after that, and later episodes never start.

Which steps count toward accuracy (one rule everywhere). A step counts when its env was
still running and the expert had a path to the goal on its map at the state the action
was taken in (``"expert_reachable"`` True; an env without that key counts every running
step). Where the goal is unreachable on the expert's map its label is a fixed value, not
a plan, and the DAgger loss masks those steps too. On the grid maps of
:class:`~memnav_rl.envs.MapSpec` the expert always has a path (its map holds only walls it
saw, and the free space of a map is connected), so there every step counts.

Two weightings of one accuracy, named wherever an accuracy is reported:

- ``accuracy_steps``: counted steps pooled over the episodes,
  ``sum(agree_steps) / sum(scored_steps)``; long episodes weigh more.
- ``accuracy_episodes``: the mean over episodes of ``agree_steps / scored_steps``
  (an episode with no counted step is left out); every map weighs the same. This is
  the paper's table weighting and ``evaluate``'s ``class_accuracy`` column.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp

__all__ = [
    "REACHABLE_KEY",
    "Rollout",
    "accuracy_episodes",
    "accuracy_steps",
    "episode_accuracy",
    "label_agreement",
    "rollout_episodes",
]

#: The expert's key telling a meaningful label (a path to the goal exists) from a fixed one.
REACHABLE_KEY = "expert_reachable"


def accuracy_steps(agree_steps: Sequence[int] | np.ndarray, scored_steps: Sequence[int] | np.ndarray) -> float:
    """Accuracy pooled over the counted steps of all episodes; NaN when none counted.

    >>> accuracy_steps([3, 1], [4, 1])
    0.8
    """
    agree = np.asarray(agree_steps, dtype=np.float64)
    scored = np.asarray(scored_steps, dtype=np.float64)
    total = float(scored.sum())
    return float(agree.sum()) / total if total > 0 else float("nan")


def accuracy_episodes(agree_steps: Sequence[int] | np.ndarray, scored_steps: Sequence[int] | np.ndarray) -> float:
    """Mean over episodes of each episode's accuracy; episodes with no counted step are
    left out; NaN when none is left.

    >>> accuracy_episodes([3, 1], [4, 1])
    0.875
    """
    acc = episode_accuracy(agree_steps, scored_steps)
    acc = acc[~np.isnan(acc)]
    return float(acc.mean()) if acc.size else float("nan")


def episode_accuracy(agree_steps: Sequence[int] | np.ndarray, scored_steps: Sequence[int] | np.ndarray) -> np.ndarray:
    """``[B]`` float64: ``agree_steps / scored_steps`` per episode, NaN where nothing counted."""
    agree = np.asarray(agree_steps, dtype=np.float64)
    scored = np.asarray(scored_steps, dtype=np.float64)
    out = np.full(agree.shape, np.nan)
    np.divide(agree, scored, out=out, where=scored > 0)
    return out


@dataclass(frozen=True)
class Rollout:
    """The first episode of each of ``B`` envs; every array is ``[B]`` numpy.

    Attributes:
        success: the episode reached the goal (terminal reward > 0).
        collision: it ended in a wall (terminal reward < 0).
        truncated: neither within the step limit.
        steps: actions taken until the episode ended (the terminal action included).
        scored_steps: the steps that count toward accuracy (module doc: the expert had a
            path).
        agree_steps: counted steps whose action matched the expert's label.
    """

    success: np.ndarray
    collision: np.ndarray
    truncated: np.ndarray
    steps: np.ndarray
    scored_steps: np.ndarray
    agree_steps: np.ndarray

    def accuracy(self) -> np.ndarray:
        """``[B]`` per-episode accuracy, NaN where no step counted."""
        return episode_accuracy(self.agree_steps, self.scored_steps)

    @property
    def accuracy_steps(self) -> float:
        """Counted steps pooled over episodes (:func:`accuracy_steps`)."""
        return accuracy_steps(self.agree_steps, self.scored_steps)

    @property
    def accuracy_episodes(self) -> float:
        """Mean of the per-episode accuracies (:func:`accuracy_episodes`)."""
        return accuracy_episodes(self.agree_steps, self.scored_steps)

    def scores(self) -> dict[str, float]:
        """What the validators report: ``{"success", "accuracy", "accuracy_steps",
        "accuracy_episodes"}``. ``"success"`` is the fraction of episodes that reached the
        goal; ``"accuracy"``, what the trainer ranks checkpoints by, is ``accuracy_steps``,
        or 0.0 where no step counted, so that ranking stays a total order."""
        pooled = self.accuracy_steps
        return {
            "success": float(self.success.mean()),
            "accuracy": 0.0 if np.isnan(pooled) else pooled,
            "accuracy_steps": pooled,
            "accuracy_episodes": self.accuracy_episodes,
        }

    @staticmethod
    def concat(parts: Sequence[Rollout]) -> Rollout:
        """The rollouts of consecutive chunks of envs, as one."""
        fields = Rollout.__dataclass_fields__
        return Rollout(**{f: np.concatenate([getattr(p, f) for p in parts]) for f in fields})


def label_agreement(td: TensorDictBase) -> torch.Tensor:
    """``[B]`` bool: the policy's ``"action"`` equals the expert's ``"expert_action"``."""
    batch = td.batch_size[0]
    return td.get("action").reshape(batch) == td.get("expert_action").reshape(batch)


def rollout_episodes(
    env: EnvBase,
    policy: Callable[[TensorDictBase], TensorDictBase],
    max_steps: int,
    *,
    agree: Callable[[TensorDictBase], torch.Tensor] = label_agreement,
    on_step: Callable[[TensorDictBase, torch.Tensor], None] | None = None,
    active_only: bool = False,
) -> Rollout:
    """Run the first episode of every env of ``env`` (a fresh reset) and score it.

    The caller picks the exploration type (greedy: ``ExplorationType.DETERMINISTIC``)
    and ``torch.no_grad()``.

    Args:
        env: a batched env, batch size ``[B]``, whose steps carry the expert's label (and
            ``"expert_reachable"`` ``[B, 1]`` where it has one) and the policy's primer.
        policy: ``td -> td`` writing ``"action"``.
        max_steps: steps at most; an episode still running then is truncated.

    Keyword Args:
        agree: ``td -> [B] bool``, called after the policy and before the step: whether
            each env's action matches its label (default: :func:`label_agreement`). It
            may check ``"action"`` and normalise it in place (dtype), raising on a
            malformed one.
        on_step: ``(td, active)``, called after each step with ``td`` holding
            ``"next"`` and ``active`` ``[B]`` the envs that stepped (for paths,
            trajectories).
        active_only: call the policy on the running envs only and scatter its outputs
            back to ``[B]`` (a long tail of few running episodes then costs few rows);
            the finished rows keep stale outputs that nothing reads.

    Returns:
        A :class:`Rollout`.

    >>> from torchrl.envs import TransformedEnv
    >>> from memnav_rl.envs import GridNavEnv, MapSpec
    >>> from memnav_rl.experts import AStarExpert, ExpertPolicy
    >>> env = TransformedEnv(GridNavEnv([MapSpec("cul_de_sac", 4, 0)], batch_size=[1]),
    ...                      AStarExpert())
    >>> run = rollout_episodes(env, ExpertPolicy(), 40)
    >>> run.success.tolist(), run.steps.tolist(), run.accuracy_steps
    ([True], [14], 1.0)
    """
    batch = env.batch_size[0]
    device = env.device
    td = env.reset()
    missing = _missing_in_keys(policy, td)
    if missing:
        raise ValueError(
            f"policy reads keys the env does not provide: {missing}; "
            f"available: {sorted(str(k) for k in td.keys(True))}"
        )
    active = torch.ones(batch, dtype=torch.bool, device=device)
    success = torch.zeros(batch, dtype=torch.bool, device=device)
    collision = torch.zeros_like(success)
    steps = torch.zeros(batch, dtype=torch.long, device=device)
    scored = torch.zeros_like(steps)
    agreed = torch.zeros_like(steps)
    buffers: dict[Any, torch.Tensor] = {}
    for _ in range(max_steps):
        td = _act(policy, td, active, buffers) if active_only else policy(td)
        match = agree(td).reshape(batch)
        counts = active.clone()
        reachable = td.get(REACHABLE_KEY, None)
        if reachable is not None:
            counts &= reachable.reshape(batch).bool()
        # Only the running envs step (TorchRL's partial steps): a finished env neither
        # moves nor feeds the expert anything after its episode's end.
        td.set("_step", active.clone())
        td = env.step(td)
        if on_step is not None:
            on_step(td, active)
        nxt = td.get("next")
        done = nxt.get("done").reshape(batch)
        terminated = nxt.get("terminated").reshape(batch)
        reward = nxt.get("reward").reshape(batch)
        steps += active.long()
        scored += counts.long()
        agreed += (counts & match).long()
        ended = active & done
        success |= ended & terminated & (reward > 0)
        collision |= ended & terminated & (reward < 0)
        active = active & ~done
        if not bool(active.any()):
            break
        td = step_mdp(td, exclude_done=False)
    return Rollout(
        success=success.cpu().numpy(),
        collision=collision.cpu().numpy(),
        truncated=(~(success | collision)).cpu().numpy(),
        steps=steps.cpu().numpy(),
        scored_steps=scored.cpu().numpy(),
        agree_steps=agreed.cpu().numpy(),
    )


def _missing_in_keys(policy: object, td: TensorDictBase) -> list[Any]:
    in_keys = getattr(policy, "in_keys", None) or []
    present = set(td.keys(include_nested=True, leaves_only=False))
    # A one-element tuple key ("observation",) names the root key "observation".
    flat = [k[0] if isinstance(k, tuple) and len(k) == 1 else k for k in in_keys]
    return [k for k, f in zip(in_keys, flat) if f not in present]


def _act(
    policy: Callable[[TensorDictBase], TensorDictBase],
    td: TensorDictBase,
    active: torch.Tensor,
    buffers: dict[Any, torch.Tensor],
) -> TensorDictBase:
    """Call the policy on the envs still running only and scatter its outputs to ``[B]``.

    Finished envs are dropped from the policy's batch. Their rows of the outputs keep
    stale values (``buffers`` holds one ``[B, ...]`` tensor per output key, reused from
    step to step); the env ignores them under ``"_step"`` and they are never counted.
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
