"""The greedy rollout primitive and the accuracy rule, where evaluation users look for them.

:func:`rollout_episodes` runs the first episode of every env of a batch (partial steps,
the policy greedy under the caller's exploration type) and counts success, collisions and
the steps that agree with the expert; :func:`evaluate`, :func:`evaluate_se2`,
:class:`SE2Validation` and :class:`~memnav_rl.trainers.GreedyValidation` all run it.

The rule for which steps count toward accuracy, and the two weightings
(``accuracy_steps``: pooled over steps; ``accuracy_episodes``: mean of per-episode
accuracies), are documented in :mod:`memnav_rl._rollout`, which holds the code: it sits at
the package root, importing no wing, so that the trainers (left of evaluation in the
import chain) run the same loop without importing ``memnav_rl.evaluation``.

>>> accuracy_steps([3, 1], [4, 1]), accuracy_episodes([3, 1], [4, 1])
(0.8, 0.875)
"""

from memnav_rl._rollout import (
    REACHABLE_KEY,
    Rollout,
    accuracy_episodes,
    accuracy_steps,
    episode_accuracy,
    label_agreement,
    rollout_episodes,
)

__all__ = [
    "REACHABLE_KEY",
    "Rollout",
    "accuracy_episodes",
    "accuracy_steps",
    "episode_accuracy",
    "label_agreement",
    "rollout_episodes",
]
