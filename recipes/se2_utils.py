"""Builders of the DAgger recipe for ``env=se2``: the velocity-actuated robot in SE(2)
(docs/se2.md).

The same functions as ``recipes/utils.py``'s grid builders, with the same signatures (that
module's docstring lists them), for ``SE2NavEnv`` + ``SE2Expert``: a picklable worker env,
the policy's action head and sizes, the loss's label and objective, the validator, the
final evaluator and where its episodes go. Each takes the ``env`` config section
(``recipes/config/env/se2.yaml``).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import torch
from torchrl.envs import EnvBase, TransformedEnv
from utils import (  # recipes/utils.py: the checks and the map filter every env shares
    ConfigError,
    check_choice,
    check_int,
    check_kind,
    check_map_set,
    check_number,
    check_seed,
    maps_from,
    select_kind,
)

from memnav_rl.envs import KINDS, MapSpec, SE2NavEnv
from memnav_rl.envs.se2 import DEFAULT_PRIMITIVES
from memnav_rl.evaluation import SE2Validation, evaluate_se2, se2_eval_set
from memnav_rl.experts import SE2Expert, SE2LatticeExpert
from memnav_rl.modules import CONTINUOUS_HEADS, MIXTURE_COMPONENTS

ACTIONS = ("primitives", "continuous")
#: ``SE2NavEnv``'s start headings: towards the goal, or drawn uniformly.
START_HEADINGS = ("goal", "random")
#: ``env.expert``: the teacher whose labels the policy imitates while training.
EXPERTS = {"pursuit": SE2Expert, "lattice": SE2LatticeExpert}
#: ``loss.continuous``: the objectives of the ``(v, ω)`` head.
CONTINUOUS_OBJECTIVES = ("gaussian_nll", "mse")
#: ``loss.continuous`` per ``env.continuous_head``; ``null`` takes the first, the head's
#: own negative log-likelihood.
HEAD_OBJECTIVES = {"gaussian": CONTINUOUS_OBJECTIVES, "mixture": ("mixture_nll",),
                   "anchored": ("anchored_nll", "mixture_nll")}
#: The ``env`` keys passed to ``SE2NavEnv`` as they are.
ENV_KEYS = ("dt", "v_max", "w_max", "robot_radius", "goal_radius", "start_heading")

__all__ = ["ACTIONS", "CONTINUOUS_HEADS", "ENV_KEYS", "HEAD_OBJECTIVES", "KINDS", "action_of",
           "check_env", "continuous_head_of", "env_kwargs", "label_key", "loss_kwargs",
           "make_env", "make_evaluator", "make_validator", "maps_of", "policy_kwargs",
           "save_result"]


def action_of(env_cfg: Mapping[str, Any]) -> str:
    """``env.action``, checked: ``"primitives"`` or ``"continuous"``."""
    action = str(env_cfg.get("action", "primitives"))
    if action not in ACTIONS:
        raise ValueError(f"env.action must be one of {ACTIONS}, got {action!r}")
    return action


def continuous_head_of(env_cfg: Mapping[str, Any]) -> str:
    """``env.continuous_head``, checked: ``"gaussian"`` (default), ``"mixture"`` or
    ``"anchored"`` (the ``(v, ω)`` head of ``env.action=continuous``)."""
    return check_choice("env.continuous_head", env_cfg.get("continuous_head", "gaussian"),
                        CONTINUOUS_HEADS)


def check_env(env_cfg: Mapping[str, Any]) -> None:
    """Check the ``env=se2`` section (``recipes/config/env/se2.yaml``)."""
    check_choice("env.action", env_cfg.get("action", "primitives"), ACTIONS)
    continuous_head_of(env_cfg)
    if env_cfg.get("components") is not None:
        check_int("env.components", env_cfg["components"])
    check_seed("env.seed", env_cfg.get("seed", 0))
    for key in ("train_maps", "val_maps"):
        check_map_set(f"env.{key}", env_cfg.get(key, "train"))
    for key in ("train_kind", "eval_kind"):
        check_kind(f"env.{key}", env_cfg.get(key))
    for key in ("envs_per_worker", "max_steps", "val_stride", "val_max_steps"):
        if key in env_cfg:
            check_int(f"env.{key}", env_cfg[key])
    for key in ("dt", "v_max", "w_max", "robot_radius", "goal_radius"):
        check_number(f"env.{key}", env_cfg.get(key), optional=True)
    if env_cfg.get("start_heading") is not None:
        check_choice("env.start_heading", env_cfg["start_heading"], START_HEADINGS)
    start_offsets_of(env_cfg)
    check_choice("env.expert", env_cfg.get("expert", "pursuit"), tuple(EXPERTS))


def env_kwargs(env_cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The ``SE2NavEnv`` keyword arguments of ``env_cfg`` (those set, not null)."""
    return {k: env_cfg[k] for k in ENV_KEYS if env_cfg.get(k) is not None}


def maps_of(name: str, kind: str | None = None, stride: int = 1) -> list[MapSpec]:
    """A map set by name, optionally one ``kind`` only, every ``stride``-th map
    (``utils.maps_from``)."""
    return maps_from(name, stride, kind=kind)


def _build_env(maps: list[MapSpec], batch_size: int, max_steps: int, action: str,
               seed: int | None, kwargs: dict[str, Any], expert: str = "pursuit") -> EnvBase:
    env = SE2NavEnv(maps, batch_size=[batch_size], max_steps=max_steps, action=action,
                    seed=seed, **kwargs)
    return TransformedEnv(env, EXPERTS[expert]())


def start_offsets_of(env_cfg: Mapping[str, Any]) -> list[int] | None:
    """``env.start_offsets``, checked: ``None`` (the maps' own start, 3 cells before the
    obstacle) or a non-empty list of ints ``>= 1``, each training map repeated once per
    offset."""
    offsets = env_cfg.get("start_offsets")
    if offsets is None:
        return None
    if isinstance(offsets, (str, bytes)) or not hasattr(offsets, "__iter__") or not list(offsets):
        raise ConfigError("env.start_offsets", offsets, "null or a non-empty list of ints >= 1")
    return [check_int(f"env.start_offsets[{i}]", o) for i, o in enumerate(offsets)]


def training_maps(env_cfg: Mapping[str, Any]) -> list[MapSpec]:
    """The training maps: ``env.train_maps`` of ``env.train_kind``, each once per
    ``env.start_offsets`` entry when given (the same obstacle, the robot that many cells
    before it; the goal stays as far past it).

    >>> [(m.length, m.start_offset) for m in training_maps(
    ...     {"train_kind": "cul_de_sac", "start_offsets": [2, 4]})][:3]
    [(2, 2), (2, 4), (2, 2)]
    """
    maps = maps_of(str(env_cfg.get("train_maps", "train")), env_cfg.get("train_kind"))
    offsets = start_offsets_of(env_cfg)
    if offsets is None:
        return maps
    return [dataclasses.replace(m, start_offset=o) for m in maps for o in offsets]


def make_env(env_cfg: Mapping[str, Any]) -> Callable[[], EnvBase]:
    """A picklable factory of one worker's env: ``SE2NavEnv`` on the training maps + the
    expert of ``env.expert`` (``pursuit``: :class:`SE2Expert`; ``lattice``:
    :class:`SE2LatticeExpert`, which plans in the primitives).

    >>> env = make_env({"train_maps": "train", "envs_per_worker": 2, "max_steps": 50})()
    >>> sorted(k for k in env.reset().keys() if k.startswith("expert"))
    ['expert_action', 'expert_primitive', 'expert_reachable']
    """
    maps = training_maps(env_cfg)
    return functools.partial(
        _build_env, maps, int(env_cfg.get("envs_per_worker", 16)),
        int(env_cfg.get("max_steps", 400)), action_of(env_cfg), None, env_kwargs(env_cfg),
        str(env_cfg.get("expert", "pursuit")),
    )


def policy_kwargs(env_cfg: Mapping[str, Any]) -> dict[str, Any]:
    """``make_policy`` arguments the env fixes: the observation width and the action head.

    Primitives: ``num_actions`` = the number of primitives (a categorical head).
    Continuous: a 2-d ``(v, ω)`` head on the env's box ``[0, v_max] x [−w_max, w_max]``:
    one Gaussian, or with ``env.continuous_head=mixture`` a mixture of ``env.components``
    Gaussians (default 5), or with ``env.continuous_head=anchored`` one Gaussian component
    per motion primitive, each anchored at the primitive's ``(v, ω)`` (the env's own
    float32 values, so a mean on its anchor is the primitive exactly).

    >>> policy_kwargs({"action": "continuous", "continuous_head": "mixture", "components": 3})[
    ...     "components"]
    3
    """
    probe = SE2NavEnv([MapSpec("cul_de_sac", 2, 0)], batch_size=[1], **env_kwargs(env_cfg))
    obs_dim = int(probe.observation_spec["observation"].shape[-1])
    if action_of(env_cfg) == "primitives":
        return {"obs_dim": obs_dim, "num_actions": len(DEFAULT_PRIMITIVES)}
    kwargs = {
        "obs_dim": obs_dim,
        "num_actions": 2,
        "action": "continuous",
        "action_low": [0.0, -probe.w_max],
        "action_high": [probe.v_max, probe.w_max],
    }
    if continuous_head_of(env_cfg) == "mixture":
        kwargs["continuous_head"] = "mixture"
        kwargs["components"] = int(env_cfg.get("components") or MIXTURE_COMPONENTS)
    elif continuous_head_of(env_cfg) == "anchored":
        kwargs["continuous_head"] = "anchored"
        kwargs["anchors"] = probe.primitives.tolist()
    return kwargs


def loss_kwargs(env_cfg: Mapping[str, Any], loss_cfg: Mapping[str, Any]) -> dict[str, Any]:
    """``DAggerLoss`` arguments for the env's action: the objective (cross-entropy on the
    primitives, ``loss.continuous`` on ``(v, ω)``: one of :data:`HEAD_OBJECTIVES` of
    ``env.continuous_head``, null for the head's own negative log-likelihood).

    >>> loss_kwargs({"action": "continuous", "continuous_head": "mixture"}, {})
    {'objective': 'mixture_nll'}
    """
    if action_of(env_cfg) == "primitives":
        return {"objective": "cross_entropy"}
    head = continuous_head_of(env_cfg)
    allowed = HEAD_OBJECTIVES[head]
    objective = loss_cfg.get("continuous") or allowed[0]
    if head == "gaussian":
        return {"objective": check_choice("loss.continuous", objective, allowed)}
    if objective not in allowed:  # say why: the accepted objectives depend on the head
        raise ConfigError("loss.continuous", objective,
                          f"one of {allowed} or null with env.continuous_head={head!r}")
    return {"objective": objective}


def label_key(env_cfg: Mapping[str, Any]) -> str:
    """The expert label the loss fits and the mixing copies."""
    return "expert_primitive" if action_of(env_cfg) == "primitives" else "expert_action"


def make_validator(env_cfg: Mapping[str, Any]) -> SE2Validation:
    """Greedy success and agreement on ``env.val_maps`` (of ``env.train_kind``), stride
    ``env.val_stride``, each map once."""
    maps = maps_of(str(env_cfg.get("val_maps", "train")), env_cfg.get("train_kind"),
                   int(env_cfg.get("val_stride", 1)))
    return SE2Validation(maps, action_of(env_cfg), int(env_cfg.get("val_max_steps", 400)),
                         env_kwargs(env_cfg))


def make_evaluator(env_cfg: Mapping[str, Any], set_name: str = "interp") -> Callable[..., Any]:
    """``(policy, label=None) -> SE2EvalResult`` on a test set's maps of ``env.eval_kind``
    (null: both kinds), with the SE(2) step limits; the returned function also takes
    ``exploration`` and ``sample_seed`` (:func:`evaluate_se2`)."""
    test = se2_eval_set(set_name)
    maps = select_kind(test.maps, env_cfg.get("eval_kind"), set_name)
    action, kwargs = action_of(env_cfg), env_kwargs(env_cfg)

    def run(policy: torch.nn.Module, label: str | None = None, exploration: str = "greedy",
            sample_seed: int = 0):
        return evaluate_se2(policy, maps, test.max_steps, action=action,
                            env_kwargs=kwargs, label=label, exploration=exploration,
                            sample_seed=sample_seed)

    return run


def save_result(result: Any, path_stem: Path) -> Path:
    """The evaluation's episodes at ``path_stem.json`` (``SE2EvalResult.to_json``; the
    SE(2) table of ``recipes/se2_table.py`` reads it back)."""
    return result.to_json(Path(path_stem).with_suffix(".json"))
