"""Builders for the DAgger recipe: environments, policy, optimizer, beta, validator, logger.

Each takes plain values (or a Hydra config section) and returns a ready TorchRL object, so
``recipes/dagger_dnc.py`` reads like Algorithm 1 and these pieces stay reusable.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torchrl.envs import EnvBase, TransformedEnv

from memnav_rl.envs import GridNavEnv, MapSpec, map_set
from memnav_rl.experts import AStarExpert
from memnav_rl.modules import make_policy as _make_policy
from memnav_rl.trainers import GreedyValidation, LinearBeta

OPTIMIZERS = ("rmsprop", "adam")


def maps_from(name: str, stride: int = 1, max_length: int | None = None) -> list[MapSpec]:
    """A map set by name, every ``stride``-th map, optionally only lengths <= ``max_length``."""
    if not isinstance(stride, int) or stride < 1:
        raise ValueError(f"stride must be a positive int, got {stride!r}")
    maps = map_set(name)
    if max_length is not None:
        maps = [m for m in maps if m.length <= max_length]
        if not maps:
            raise ValueError(f"max_length={max_length} leaves no map of set {name!r}")
    return maps[::stride]


def _build_env(
    maps: Sequence[MapSpec] | str, batch_size: int, max_steps: int, sampling: str, seed: int | None
) -> EnvBase:
    env = GridNavEnv(maps, batch_size=[batch_size], max_steps=max_steps, sampling=sampling, seed=seed)
    return TransformedEnv(env, AStarExpert())


def make_env(
    maps: Sequence[MapSpec] | str = "train",
    batch_size: int = 16,
    max_steps: int = 200,
    sampling: str = "random",
    seed: int | None = None,
) -> Callable[[], EnvBase]:
    """A picklable factory of one worker's env: ``GridNavEnv`` + ``AStarExpert``.

    >>> env = make_env("train", batch_size=2)()
    >>> sorted(k for k in env.reset().keys() if k.startswith("expert"))
    ['expert_action', 'expert_reachable']
    """
    if isinstance(maps, str):
        maps = map_set(maps)
    return functools.partial(_build_env, list(maps), batch_size, max_steps, sampling, seed)


def make_policy(model_cfg: Mapping[str, Any]) -> torch.nn.Module:
    """``memnav_rl.modules.make_policy(**model_cfg)`` (keys: ``arch`` and its sizes)."""
    cfg = {k: v for k, v in dict(model_cfg).items() if v is not None}
    return _make_policy(**cfg)


def l2_group(policy: torch.nn.Module, group: str = "auto") -> list[torch.nn.Parameter]:
    """The parameters an L2 penalty (or decoupled weight decay) acts on.

    ``"auto"``: the policy's own declaration (``regularized_parameters()``: the memory and
    LSTM group of ``dnc_reg``, empty for the other archs). ``"lstm"``: the parameters of
    the policy's LSTM layer (the ``lstm`` arch's memory), so the paper's penalty can be
    tried on the LSTM too.
    """
    if group == "auto":
        return list(getattr(policy, "regularized_parameters", list)())
    if group == "lstm":
        params = [p for name, p in policy.named_parameters() if ".lstm." in f".{name}"]
        if not params:
            raise ValueError(f"l2_group='lstm' but the policy ({getattr(policy, 'arch', '?')}) has no LSTM layer")
        return params
    raise ValueError(f"loss.l2_group must be 'auto' or 'lstm', got {group!r}")


def make_optimizer(
    policy: torch.nn.Module,
    optim_cfg: Mapping[str, Any],
    decay_params: Sequence[torch.nn.Parameter] = (),
    weight_decay: float = 0.0,
) -> torch.optim.Optimizer:
    """RMSProp (the paper) or Adam over the policy's parameters.

    With ``weight_decay > 0``, ``decay_params`` get decoupled weight decay (Adam becomes
    AdamW on that group: θ ← θ − lr·λ·θ each step, apart from the adaptive gradient step);
    the other parameters get none. RMSProp has no decoupled form in torch, so that
    combination is refused.
    """
    name = str(optim_cfg.get("name", "rmsprop")).lower()
    lr = float(optim_cfg.get("lr", 1e-4))
    eps = float(optim_cfg.get("eps", 1e-8))
    if name not in OPTIMIZERS:
        raise ValueError(f"optim.name must be one of {OPTIMIZERS}, got {name!r}")
    if weight_decay < 0:
        raise ValueError(f"weight_decay must be >= 0, got {weight_decay!r}")
    if weight_decay > 0:
        if name != "adam":
            raise ValueError(
                f"decoupled weight decay (loss.l2_norm=decoupled) needs optim.name=adam, got {name!r}"
            )
        decay_ids = {id(p) for p in decay_params}
        if not decay_ids:
            raise ValueError("decoupled weight decay needs a non-empty parameter group")
        groups = [
            {"params": [p for p in policy.parameters() if id(p) in decay_ids], "weight_decay": weight_decay},
            {"params": [p for p in policy.parameters() if id(p) not in decay_ids], "weight_decay": 0.0},
        ]
        return torch.optim.AdamW(groups, lr=lr, eps=eps)
    if name == "rmsprop":
        return torch.optim.RMSprop(
            policy.parameters(), lr=lr, alpha=float(optim_cfg.get("alpha", 0.99)), eps=eps
        )
    return torch.optim.Adam(policy.parameters(), lr=lr, eps=eps)


def make_beta(beta_cfg: Mapping[str, Any] | float | None) -> float | LinearBeta:
    """``beta`` of the trainer: a float, or ``{start, end, frames}`` for :class:`LinearBeta`."""
    if beta_cfg is None:
        return 0.0
    if isinstance(beta_cfg, (int, float)):
        return float(beta_cfg)
    start = float(beta_cfg.get("start", 0.0))
    end = float(beta_cfg.get("end", 0.0))
    if start == end:
        return start
    return LinearBeta(start, end, int(beta_cfg.get("frames", 1)))


def make_validator(maps: Sequence[MapSpec], max_steps: int = 200) -> GreedyValidation:
    """Greedy success rate and accuracy on ``maps``, each env running one map once."""
    maps = list(maps)
    return GreedyValidation(make_env(maps, len(maps), max_steps, "cycle", seed=0), max_steps)


def make_logger(logger_cfg: Mapping[str, Any], exp_name: str, log_dir: str):
    """A TorchRL logger: ``csv`` (default), ``tensorboard`` or ``wandb`` (when installed)."""
    from torchrl.record.loggers import get_logger

    backend = str(logger_cfg.get("backend", "csv") or "")
    if not backend:
        return None
    kwargs: dict[str, Any] = {}
    if backend == "wandb":
        kwargs["wandb_kwargs"] = {"project": logger_cfg.get("project", "memnav_rl")}
    return get_logger(backend, logger_name=log_dir, experiment_name=exp_name, **kwargs)


def make_evaluator(set_name: str = "interp") -> Callable[[torch.nn.Module], Any]:
    """``policy -> EvalResult`` on one of the paper's test sets (``memnav_rl.evaluation``)."""
    from memnav_rl.evaluation import eval_set, evaluate

    test = eval_set(set_name)

    def run(policy: torch.nn.Module, label: str | None = None):
        return evaluate(policy, list(test.maps), max_steps=test.max_steps, label=label)

    return run
