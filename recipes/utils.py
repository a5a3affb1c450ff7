"""Builders for the DAgger recipe: the grid env's builders, and the policy, optimizer, beta,
logger and config checks every env shares.

Each takes plain values or a Hydra config section and returns a ready TorchRL object, so
``recipes/dagger_dnc.py`` reads like Algorithm 1 and these pieces stay reusable.

An env config group (``recipes/config/env/<name>.yaml``) has one builder module with the
same functions, each taking that ``env`` section: this one for ``env=grid`` (``GridNavEnv`` +
``AStarExpert``), ``recipes/se2_utils.py`` for ``env=se2``.

- ``check_env(env_cfg)``: every key of the section checked (:class:`ConfigError`);
- ``make_env(env_cfg)``: a picklable factory of one worker's env;
- ``policy_kwargs(env_cfg)``: the ``make_policy`` arguments the env fixes;
- ``loss_kwargs(env_cfg, loss_cfg)``: the ``DAggerLoss`` objective of the env's action;
- ``label_key(env_cfg)``: the expert label the loss fits;
- ``make_validator(env_cfg)``: greedy validation on the section's validation maps;
- ``make_evaluator(env_cfg, set_name)``: ``(policy, label=None) -> result`` on a test set;
- ``save_result(result, path_stem)``: the evaluation's episodes on disk.
"""

from __future__ import annotations

import functools
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torchrl.envs import EnvBase, TransformedEnv

from memnav_rl.envs import KINDS, MAP_SETS, GridNavEnv, MapSpec, map_set
from memnav_rl.evaluation.eval_sets import EVAL_SET_NAMES
from memnav_rl.experts import AStarExpert
from memnav_rl.modules import ARCHS
from memnav_rl.modules import make_policy as _make_policy
from memnav_rl.objectives import DAggerLoss
from memnav_rl.objectives.dagger import L2_NORMS
from memnav_rl.trainers import NOISE_ON, GreedyValidation, LinearBeta, LRDecay

OPTIMIZERS = ("rmsprop", "adam")
LR_DECAYS = (None, "cosine", "linear")
#: ``collector.mode``: ``AsyncDAgger``'s modes.
MODES = ("async", "sync", "single")
#: ``loss.l2_norm``: the loss's normalisations, or the penalty moved into AdamW.
L2_SETTINGS = (*L2_NORMS, "decoupled")
L2_GROUPS = ("auto", "lstm")
#: ``loss.reduction``: ``DAggerLoss``'s reductions.
REDUCTIONS = ("window", "step")
#: ``logger.backend``: TorchRL's loggers, or ``""`` for none.
LOGGERS = ("csv", "tensorboard", "wandb", "")


# ---------------------------------------------------------------- config checks
class ConfigError(ValueError):
    """A config value the recipe cannot run with; the message names the key, the value
    received and what is accepted (``recipes/dagger_dnc.py`` prints it as one line).

    >>> str(ConfigError("model.arch", "foo", "one of ('ff', 'lstm')"))
    "model.arch must be one of ('ff', 'lstm'), got 'foo'"
    """

    def __init__(self, key: str, value: Any, accepted: str) -> None:
        super().__init__(f"{key} must be {accepted}, got {value!r}")
        self.key, self.value, self.accepted = key, value, accepted


def check_choice(key: str, value: Any, allowed: Sequence[Any]) -> Any:
    """``value`` if it is one of ``allowed``, else :class:`ConfigError`."""
    # ``True in (1,)`` holds in Python: a bool is only accepted where a bool is allowed.
    if not any(value == a and type(value) is type(a) for a in allowed):
        raise ConfigError(key, value, f"one of {tuple(allowed)}")
    return value


def check_int(key: str, value: Any, minimum: int = 1) -> int:
    """``value`` if it is an int ``>= minimum`` (not a bool), else :class:`ConfigError`."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(key, value, f"an int >= {minimum}")
    return value


def check_number(key: str, value: Any, positive: bool = True, optional: bool = False) -> float | None:
    """``value`` as a float if it is a finite number ``> 0`` (``>= 0`` with
    ``positive=False``; ``None`` too with ``optional``), else :class:`ConfigError`."""
    if value is None and optional:
        return None
    accepted = f"a finite number {'> 0' if positive else '>= 0'}" + (" or null" if optional else "")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(key, value, accepted)
    if not math.isfinite(value) or value < 0 or (positive and value == 0):
        raise ConfigError(key, value, accepted)
    return float(value)


def check_flag(key: str, value: Any) -> bool:
    """``value`` if it is a bool, else :class:`ConfigError`."""
    return check_choice(key, value, (True, False))


def process_start() -> float:
    """The ``time.perf_counter()`` reading at which this process started.

    From the kernel's start time of the process (Linux ``/proc/self/stat``, 10 ms ticks),
    so that the interpreter's start-up and the imports count; elsewhere, now.
    """
    now = time.perf_counter()
    try:
        fields = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
        started = int(fields[19]) / os.sysconf("SC_CLK_TCK")  # seconds after boot
        age = time.clock_gettime(time.CLOCK_BOOTTIME) - started
    except (OSError, ValueError, IndexError, AttributeError):
        return now
    return now - age if 0.0 <= age < 86400.0 else now


#: The validation keys ``target.key`` may name (env=se2 validates one kind: ``success``).
TARGET_KEYS = ("success", *(f"success_{kind}" for kind in KINDS))


def check_config(cfg: Mapping[str, Any]) -> None:
    """Check the sections every env shares (``collector``, ``model``, ``optim``, ``loss``,
    ``logger``, ``eval``, ``target``); the env's builder module checks ``env`` (``check_env``), and
    ``make_backend`` ``collector.backend`` and its options.

    >>> try:
    ...     check_config({"model": {"arch": "foo"}})
    ... except ConfigError as err:
    ...     print(err)
    model.arch must be one of ('ff', 'lstm', 'dnc', 'dnc_reg', 'gru', 'transformer', 'lru'), got 'foo'
    """
    section = functools.partial(_section, cfg)
    collector, model, optim = section("collector"), section("model"), section("optim")
    loss, logger, evaluation = section("loss"), section("logger"), section("eval")
    check_choice("model.arch", model.get("arch", "dnc_reg"), ARCHS)
    if model.get("hidden") is not None:
        check_int("model.hidden", model["hidden"])
    check_choice("collector.mode", collector.get("mode", "async"), MODES)
    for key in ("num_workers", "window", "total_frames"):
        if key in collector:
            check_int(f"collector.{key}", collector[key])
    check_choice("optim.name", str(optim.get("name", "rmsprop")).lower(), OPTIMIZERS)
    check_number("optim.lr", optim.get("lr", 1e-4))
    check_number("optim.max_grad_norm", optim.get("max_grad_norm"), optional=True)
    check_choice("optim.decay", optim.get("decay"), LR_DECAYS)
    end = check_number("optim.decay_end", optim.get("decay_end", 0.0), positive=False)
    if end > 1:
        raise ConfigError("optim.decay_end", optim["decay_end"], "a fraction of optim.lr in [0, 1]")
    check_number("loss.l2_lambda", loss.get("l2_lambda"), positive=False, optional=True)
    check_choice("loss.l2_norm", loss.get("l2_norm", "mean"), L2_SETTINGS)
    check_choice("loss.l2_group", loss.get("l2_group", "auto"), L2_GROUPS)
    check_choice("loss.reduction", loss.get("reduction", "window"), REDUCTIONS)
    check_flag("loss.mask_unreachable", loss.get("mask_unreachable", True))
    _check_schedule("loss.beta", loss.get("beta"), "a number in [0, 1] or {start, end, frames}")
    _check_schedule("loss.noise", loss.get("noise"),
                    "a number in [0, 1], {start, end, frames} (or null: no noise)")
    check_choice("loss.noise_on", loss.get("noise_on", "all"), NOISE_ON)
    check_choice("logger.backend", logger.get("backend", "csv") or "", LOGGERS)
    for key in ("log_every", "validate_every"):
        if key in logger:
            check_int(f"logger.{key}", logger[key])
    check_flag("logger.progress_bar", logger.get("progress_bar", True))
    check_choice("eval.set", evaluation.get("set", "interp"), EVAL_SET_NAMES)
    check_flag("eval.enabled", evaluation.get("enabled", True))
    target = section("target")
    success = check_number("target.success", target.get("success"), optional=True)
    if success is not None and not 0 < success <= 1:
        raise ConfigError("target.success", target["success"], "a number in (0, 1] or null")
    check_choice("target.key", target.get("key", "success"), TARGET_KEYS)


def _section(cfg: Mapping[str, Any], name: str) -> Mapping[str, Any]:
    section = cfg.get(name)
    if section is None:
        return {}
    if not isinstance(section, Mapping):
        raise ConfigError(name, section, "a config section")
    return section


def check_seed(key: str, value: Any) -> int:
    """A seed: an int >= 0 (torch, numpy and the map sets all take it)."""
    return check_int(key, value, minimum=0)


def check_map_set(key: str, value: Any) -> str:
    """A map set's name (:data:`memnav_rl.envs.MAP_SETS`)."""
    return check_choice(key, value, MAP_SETS)


def check_kind(key: str, value: Any) -> str | None:
    """An obstacle kind (:data:`memnav_rl.envs.KINDS`) or ``None`` (both kinds)."""
    return check_choice(key, value, (*KINDS, None))


# ---------------------------------------------------------------- maps
def maps_from(
    name: str, stride: int = 1, max_length: int | None = None, kind: str | None = None
) -> list[MapSpec]:
    """A map set by name, optionally only lengths <= ``max_length`` and one ``kind``, then
    every ``stride``-th map.

    >>> [(m.kind, m.length) for m in maps_from("train", stride=20, kind="cul_de_sac")]
    [('cul_de_sac', 2), ('cul_de_sac', 12)]
    """
    if not isinstance(stride, int) or stride < 1:
        raise ValueError(f"stride must be a positive int, got {stride!r}")
    if kind is not None and kind not in KINDS:
        raise ValueError(f"the map kind must be one of {KINDS} or null, got {kind!r}")
    maps = [m for m in map_set(name) if kind is None or m.kind == kind]
    if max_length is not None:
        maps = [m for m in maps if m.length <= max_length]
        if not maps:
            raise ValueError(f"max_length={max_length} leaves no map of set {name!r}")
    return maps[::stride]


def select_kind(maps: Sequence[MapSpec], kind: str | None, set_name: str) -> list[MapSpec]:
    """The maps of one ``kind`` (all with ``None``); an empty result is refused."""
    chosen = [m for m in maps if kind is None or m.kind == kind]
    if not chosen:
        raise ValueError(f"eval kind {kind!r} leaves no map of set {set_name!r}")
    return chosen


# ---------------------------------------------------------------- the grid env's builders
def check_env(env_cfg: Mapping[str, Any]) -> None:
    """Check the ``env=grid`` section (``recipes/config/env/grid.yaml``)."""
    check_seed("env.seed", env_cfg.get("seed", 0))
    for key in ("train_maps", "val_maps"):
        check_map_set(f"env.{key}", env_cfg.get(key, "train"))
    for key in ("envs_per_worker", "max_steps", "val_stride", "val_max_steps"):
        if key in env_cfg:
            check_int(f"env.{key}", env_cfg[key])
    check_kind("env.eval_kind", env_cfg.get("eval_kind"))


def _build_env(
    maps: Sequence[MapSpec] | str, batch_size: int, max_steps: int, sampling: str, seed: int | None
) -> EnvBase:
    env = GridNavEnv(maps, batch_size=[batch_size], max_steps=max_steps, sampling=sampling, seed=seed)
    return TransformedEnv(env, AStarExpert())


def make_env(env_cfg: Mapping[str, Any]) -> Callable[[], EnvBase]:
    """A picklable factory of one worker's env: ``GridNavEnv`` on ``env.train_maps``
    (``env.envs_per_worker`` envs, ``env.max_steps``) + ``AStarExpert``.

    >>> env = make_env({"train_maps": "train", "envs_per_worker": 2})()
    >>> env.batch_size, sorted(k for k in env.reset().keys() if k.startswith("expert"))
    (torch.Size([2]), ['expert_action', 'expert_reachable'])
    """
    maps = maps_from(str(env_cfg.get("train_maps", "train")))
    return functools.partial(_build_env, maps, int(env_cfg.get("envs_per_worker", 16)),
                             int(env_cfg.get("max_steps", 200)), "random", None)


def policy_kwargs(env_cfg: Mapping[str, Any]) -> dict[str, Any]:
    """``make_policy`` arguments the grid env fixes: none (the defaults are its 145-d
    observation and 4 actions)."""
    return {}


def loss_kwargs(env_cfg: Mapping[str, Any], loss_cfg: Mapping[str, Any]) -> dict[str, Any]:
    """``DAggerLoss`` arguments for the grid's 4 actions: cross-entropy."""
    return {"objective": "cross_entropy"}


def label_key(env_cfg: Mapping[str, Any]) -> str:
    """The expert label the loss fits and the mixing copies: ``"expert_action"``."""
    return "expert_action"


def make_validator(env_cfg: Mapping[str, Any]) -> GreedyValidation:
    """Greedy success rate and accuracy on ``env.val_maps``, every ``env.val_stride``-th
    map, each env running one map once (``env.val_max_steps``); also the success on the
    maps of each kind (``success_cul_de_sac``, ``success_parallel_walls``)."""
    maps = maps_from(str(env_cfg.get("val_maps", "train")), int(env_cfg.get("val_stride", 1)))
    max_steps = int(env_cfg.get("val_max_steps", 200))
    groups = {kind: [i for i, m in enumerate(maps) if m.kind == kind] for kind in KINDS}
    return GreedyValidation(
        functools.partial(_build_env, maps, len(maps), max_steps, "cycle", 0),
        max_steps,
        groups={kind: index for kind, index in groups.items() if index},
    )


def make_evaluator(env_cfg: Mapping[str, Any], set_name: str = "interp") -> Callable[..., Any]:
    """``(policy, label=None) -> EvalResult`` on one of the paper's test sets, its maps of
    ``env.eval_kind`` (null: both kinds), with the set's step limit (``memnav_rl.evaluation``)."""
    from memnav_rl.evaluation import eval_set, evaluate

    test = eval_set(set_name)
    maps = select_kind(test.maps, env_cfg.get("eval_kind"), set_name)

    def run(policy: torch.nn.Module, label: str | None = None):
        return evaluate(policy, maps, max_steps=test.max_steps, label=label)

    return run


def save_result(result: Any, path_stem: Path) -> Path:
    """The evaluation's episodes at ``path_stem.csv`` (``EvalResult.to_csv``)."""
    return result.to_csv(Path(path_stem).with_suffix(".csv"))


# ---------------------------------------------------------------- shared by every env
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


def make_loss(
    policy: torch.nn.Module,
    loss_cfg: Mapping[str, Any],
    objective: str = "cross_entropy",
    label_key: str = "expert_action",
) -> tuple[DAggerLoss, list[torch.nn.Parameter], float]:
    """The DAgger loss H(mu_J, e_mu) of paper §V, its L2 group and the group's decoupled
    weight decay.

    L2 acts on a group (:func:`l2_group`: ``dnc_reg``'s own memory/LSTM group with
    ``loss.l2_group=auto``, the LSTM layer with ``lstm``); archs without a group ignore
    ``loss.l2_lambda``. ``loss.l2_norm=decoupled`` moves the penalty from the loss into
    the optimizer: the loss then has ``lambda = 0`` on the group and the returned weight
    decay is ``lambda`` (for :func:`make_optimizer`); otherwise it is 0.

    >>> loss, group, decay = make_loss(make_policy({"arch": "lstm", "hidden": 8}),
    ...                                {"l2_lambda": 0.1, "l2_group": "lstm", "l2_norm": "decoupled"})
    >>> (float(loss.l2_lambda), len(group), decay)
    (0.0, 4, 0.1)
    """
    norm = str(loss_cfg.get("l2_norm", "mean"))
    group = l2_group(policy, str(loss_cfg.get("l2_group", "auto")))
    common = {
        "mask_unreachable": bool(loss_cfg.get("mask_unreachable", True)),
        "reduction": str(loss_cfg.get("reduction", "window")),
        "objective": objective,
    }
    l2_lambda = loss_cfg.get("l2_lambda") if group else None
    loss = DAggerLoss(policy, l2_lambda=l2_lambda, l2_params=group or None,
                      l2_norm="sum" if norm == "decoupled" else norm, **common)
    weight_decay = 0.0
    if norm == "decoupled" and group:
        # loss.l2_lambda, or the policy's own (null) as the first loss resolved it
        weight_decay = float(loss.l2_lambda)
        loss = DAggerLoss(policy, l2_lambda=0.0, l2_params=group, **common)
    loss.set_keys(expert_action=label_key)  # the label the loss fits (and the mixing copies)
    return loss, group, weight_decay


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


def _check_schedule(key: str, value: Any, accepted: str) -> None:
    """A probability of the config (``loss.beta``, ``loss.noise``): null, a number in
    ``[0, 1]``, or ``{start, end, frames}`` for a linear schedule (:func:`make_schedule`)."""
    if isinstance(value, Mapping):
        for part in ("start", "end"):
            number = check_number(f"{key}.{part}", value.get(part, 0.0), positive=False)
            if number > 1:
                raise ConfigError(f"{key}.{part}", value[part], "a number in [0, 1]")
        check_int(f"{key}.frames", value.get("frames", 1))
    elif value is not None and not 0 <= check_number(key, value, positive=False) <= 1:
        raise ConfigError(key, value, accepted)


def make_schedule(cfg: Mapping[str, Any] | float | None) -> float | LinearBeta:
    """A probability of the trainer that may move with the frames (``loss.beta``,
    ``loss.noise``): 0 for null, a float, or ``{start, end, frames}`` for a linear schedule
    (:class:`LinearBeta`; a constant one is its float)."""
    if cfg is None:
        return 0.0
    if isinstance(cfg, (int, float)):
        return float(cfg)
    start = float(cfg.get("start", 0.0))
    end = float(cfg.get("end", 0.0))
    if start == end:
        return start
    return LinearBeta(start, end, int(cfg.get("frames", 1)))


def make_lr_schedule(optim_cfg: Mapping[str, Any], total_frames: int) -> LRDecay | None:
    """``lr_schedule`` of the trainer: ``optim.decay`` (``cosine`` | ``linear``) from
    ``optim.lr`` down to ``optim.decay_end`` × ``optim.lr`` at ``total_frames``; ``None``
    (no ``optim.decay``) keeps the rate constant."""
    shape = optim_cfg.get("decay")
    if shape is None:
        return None
    return LRDecay(int(total_frames), shape=str(shape), end=float(optim_cfg.get("decay_end", 0.0)))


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
