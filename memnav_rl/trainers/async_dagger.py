"""Asynchronous DAgger (paper §V, Algorithm 1) over TorchRL's multi-process collectors.

Each TorchRL worker process is a group of Algorithm 1's learner threads: a batched
environment of ``B`` learners, each running the current global policy (actions *sampled*
from it) and labelling every visited state with the expert's action
(``AStarExpert`` in the env). A worker hands over its learners' latest ``j_max = T``
steps as one ``[B, T]`` window; the learner process turns the window into one gradient
step of the global parameters ``theta`` (RMSProp) and pushes ``theta`` back to all workers
(``collector.update_policy_weights_()``). The learner trains its *own* copy of the network,
so the optimizer never writes into the weights the workers act with: those change only
when a completed update is copied into TorchRL's shared weight buffer (a copy of
microseconds; a worker step that overlaps it may see two consecutive versions). There is
no replay: every window is used once, then dropped.

Public pieces: :class:`AsyncDAgger` (the loop) and :class:`GreedyValidation` (success rate
and accuracy against the expert of the greedy policy on a fixed set of maps). The loop's
parts have their own modules, their names still importable from here:
:mod:`~memnav_rl.trainers.expert_mixing` (:class:`~memnav_rl.trainers.LinearBeta`, a beta
schedule, and :class:`~memnav_rl.trainers.ExpertMixing`, the acting policy of the workers:
the network, optionally mixed with the expert, stamped with its version),
:mod:`~memnav_rl.trainers.signals` (stop signals between updates,
:class:`~memnav_rl.trainers.TrainingInterrupted`) and
:mod:`~memnav_rl.trainers.window_state` (the collector that keeps each window's first
state only).
"""

from __future__ import annotations

import copy
import math
import os
import shutil
import signal
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules.utils import get_primers_from_module

from memnav_rl._rollout import rollout_episodes
from memnav_rl.objectives import DAggerLoss
from memnav_rl.trainers.backends import CollectorBackend, make_backend
from memnav_rl.trainers.checkpoint import (
    ensure_writable_dir,
    remove_stale_temps,
    restore_checkpoint,
    save_checkpoint,
)
from memnav_rl.trainers.expert_mixing import ExpertMixing, LinearBeta, _check_beta, _check_noise
from memnav_rl.trainers.signals import (
    TrainingInterrupted,
    _children_block_sigint,
    _StopSignals,
    _uninterrupted,
)
from memnav_rl.trainers.window_state import WindowStateCollector

__all__ = [
    "AsyncDAgger",
    "ExpertMixing",
    "GreedyValidation",
    "LinearBeta",
    "TrainingInterrupted",
    "WorkerError",
]

_MODES = ("async", "sync", "single")
_ERROR_DIR_PREFIX = "memnav_dagger_"


class WorkerError(RuntimeError):
    """A collector worker failed (raised, or died): carries its traceback when it left one."""


def _remove_stale_error_dirs() -> None:
    """Delete worker-report folders of learner processes that no longer run."""
    for folder in Path(tempfile.gettempdir()).glob(f"{_ERROR_DIR_PREFIX}*_*"):
        pid_text = folder.name[len(_ERROR_DIR_PREFIX) :].split("_", 1)[0]
        if not pid_text.isdigit() or int(pid_text) == os.getpid():
            continue
        try:
            os.kill(int(pid_text), 0)
        except ProcessLookupError:
            shutil.rmtree(folder, ignore_errors=True)
        except OSError:
            pass  # alive under another user


def _primer_of(policy: nn.Module):
    """The policy's recurrent-state primer (its own, else its submodules'), or ``None``."""
    make = getattr(policy, "make_tensordict_primer", None)
    if callable(make):
        return make()
    return get_primers_from_module(policy, warn=False)


def _report_failures(env: EnvBase, error_dir: str) -> EnvBase:
    """``env``, its failing steps and resets writing their traceback to a file in
    ``error_dir``, so the learner can show a worker's error instead of only its exit code.

    The env's own ``_step`` and ``_reset`` are wrapped on the instance (``EnvBase.step`` and
    ``reset`` call them), rather than the env in one more ``TransformedEnv``: that layer
    would clone every step's tensordict once more and redo TorchRL's step bookkeeping.
    """
    step, reset = env._step, env._reset
    path = Path(error_dir) / f"worker-{os.getpid()}.txt"

    def _step(tensordict: TensorDictBase) -> TensorDictBase:
        try:
            return step(tensordict)
        except Exception:
            path.write_text(traceback.format_exc())
            raise

    def _reset(tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        try:
            return reset(tensordict, **kwargs)
        except Exception:
            path.write_text(traceback.format_exc())
            raise

    env._step, env._reset = _step, _reset
    return env


class _EnvMaker:
    """Picklable factory: ``env_fn()`` with the policy's primer appended (unless
    ``primer=False``: a :class:`WindowStateCollector` holds the state itself); with
    ``error_dir``, a failing step or reset leaves its traceback there."""

    def __init__(
        self,
        env_fn: Callable[[], EnvBase],
        policy: nn.Module,
        error_dir: str | None = None,
        primer: bool = True,
    ) -> None:
        self.env_fn = env_fn
        self.primer = _primer_of(policy) if primer else None
        self.error_dir = error_dir

    def __call__(self) -> EnvBase:
        try:
            env = self.env_fn()
        except Exception:
            if self.error_dir is not None:
                path = Path(self.error_dir) / f"worker-{os.getpid()}.txt"
                path.write_text(traceback.format_exc())
            raise
        if not isinstance(env, EnvBase):
            raise TypeError(f"env_fn must return a torchrl EnvBase, got {type(env).__name__}")
        if self.primer is not None:
            keys = set(self.primer.primers.keys(True, True))
            have = set(env.observation_spec.keys(True, True)) | set(
                env.full_state_spec.keys(True, True)
            )
            if not keys <= have:
                # env_fn's env is usually a TransformedEnv already (the expert): the primer
                # joins its transforms (one Compose over the base env), said explicitly so
                # that TorchRL does not warn that it unwraps the nested env by default.
                env = TransformedEnv(env, self.primer.clone(), auto_unwrap=True)
        if self.error_dir is None:
            return env
        return _report_failures(env, self.error_dir)


class GreedyValidation:
    """Success rate and accuracy against the expert of the greedy policy on fixed maps.

    Each environment of ``env_fn()`` (a batched env with the ``AStarExpert`` transform,
    e.g. ``GridNavEnv(maps, batch_size=[len(maps)], sampling="cycle")``) runs its first
    episode with ``argmax`` actions, in the loop of :func:`evaluate`
    (:func:`memnav_rl.evaluation.rollout.rollout_episodes`), so both count the same steps.
    A policy with recurrent state (``policy.recurrent``, as :func:`make_policy`'s LSTM
    and DNC have) is called on the running envs only (``active_only``, as in
    ``evaluate``): the few episodes still running near the step limit cost a few rows of
    its call, not the whole batch. A feed-forward policy's rows cost less than that
    selection, so it runs on the whole batch. The scores are the same either way.

    Returns ``{"success": fraction of episodes ending in the goal (reward +1),
    "accuracy_steps": fraction of the counted steps (the expert had a path) whose action
    equals the expert's, pooled over episodes, "accuracy_episodes": the mean of the
    per-episode fractions (``evaluate``'s table weighting), "accuracy": what checkpoints
    are ranked by, ``accuracy_steps`` (0.0 where no step counted), "episodes": number of
    environments}``. With ``groups`` (a name -> the env indices of that group, e.g. the maps
    of each kind), also ``"success_<name>"``: the success fraction over those envs.

    >>> from torchrl.envs import TransformedEnv
    >>> from memnav_rl.envs import GridNavEnv, MapSpec
    >>> from memnav_rl.experts import AStarExpert, ExpertPolicy
    >>> maps = [MapSpec("cul_de_sac", 4, 0), MapSpec("parallel_walls", 6, 90)]
    >>> val = GreedyValidation(lambda: TransformedEnv(
    ...     GridNavEnv(maps, batch_size=[2], sampling="cycle"), AStarExpert()), max_steps=100)
    >>> val(ExpertPolicy())
    {'success': 1.0, 'accuracy': 1.0, 'accuracy_steps': 1.0, 'accuracy_episodes': 1.0, 'episodes': 2.0}
    >>> GreedyValidation(val.env_fn, 100, groups={"cul_de_sac": [0]})(ExpertPolicy())["success_cul_de_sac"]
    1.0
    """

    def __init__(
        self,
        env_fn: Callable[[], EnvBase],
        max_steps: int = 200,
        *,
        groups: Mapping[str, Sequence[int]] | None = None,
    ) -> None:
        if not callable(env_fn):
            raise TypeError(f"env_fn must be callable, got {type(env_fn).__name__}")
        if not isinstance(max_steps, int) or max_steps < 1:
            raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
        self.env_fn = env_fn
        self.max_steps = max_steps
        self.groups: dict[str, list[int]] = {}
        for name, members in dict(groups or {}).items():
            index = [int(i) for i in members]
            if not index or any(i < 0 for i in index):
                raise ValueError(
                    f"groups[{name!r}] must be a non-empty list of env indices >= 0, got {members!r}"
                )
            self.groups[str(name)] = index
        self._env: EnvBase | None = None

    def __call__(self, policy: TensorDictModuleBase) -> dict[str, float]:
        if self._env is None:
            self._env = _EnvMaker(self.env_fn, policy)()
        env = self._env
        envs = int(env.batch_size.numel())
        for name, index in self.groups.items():  # refused before any episode runs
            if max(index) >= envs:
                raise ValueError(
                    f"groups[{name!r}] names env {max(index)}, but the validation env has "
                    f"{envs} envs"
                )
        was_training = policy.training
        policy.eval()
        try:
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                # A memory policy on the running envs only: each row is computed on its
                # own, so the episodes are those of the whole batch, and a long tail of
                # few running episodes (a policy that loops until the step limit) costs
                # few rows of the DNC's or LSTM's step. An FF's rows are cheaper than
                # gathering and scattering them (measured: slower with it).
                active_only = bool(getattr(policy, "recurrent", False))
                run = rollout_episodes(env, policy, self.max_steps, active_only=active_only)
        finally:
            policy.train(was_training)
        out = {**run.scores(), "episodes": float(len(run.steps))}
        for name, index in self.groups.items():
            out[f"success_{name}"] = float(run.success[index].mean())
        return out

    def close(self) -> None:
        if self._env is not None and not self._env.is_closed:
            self._env.close()
        self._env = None


class AsyncDAgger:
    """Algorithm 1: workers act with the global policy and label with the expert; the
    learner takes one optimizer step per window and pushes the weights back.

    Args:
        policy: the network to train (a TensorDictModule from
            :func:`~memnav_rl.modules.make_policy`); this object is the learner's copy.
        env_fn: picklable callable returning one worker's batched env, including the
            ``AStarExpert`` transform (so ``"expert_action"`` is in every step). The
            policy's primer is appended if the env lacks it.

    Keyword Args:
        num_workers: worker processes (Algorithm 1's parallel learners, ``B`` each).
        frames_per_batch: frames of one window, ``B * T`` (``T = j_max``, 5 in the paper).
        total_frames: frames to train on (one window is used once).
        mode: ``"async"`` (default, ``MultiAsyncCollector``), ``"sync"``
            (``MultiSyncCollector``, workers stacked) or ``"single"`` (``Collector`` in
            this process: for debugging and tests).
        loss_module: defaults to ``DAggerLoss(policy)`` (L2 for ``"dnc_reg"``).
        optimizer: defaults to ``RMSprop(policy.parameters(), lr=1e-4)`` (the paper).
        beta: expert share of the acting policy: a float or a callable ``frames -> beta``
            (e.g. :class:`LinearBeta`); ``0.0`` is the paper.
        noise: probability per env and step that the acting action is replaced by a
            uniform draw from the policy's action spec (:class:`ExpertMixing`; DART-style
            noise injection): a float, or a callable ``frames -> noise`` (e.g.
            :class:`LinearBeta` as a linear schedule), set on the workers with each weight
            push as beta is; ``0.0`` (default) is the paper.
        noise_on: ``"all"`` (default): the noise may replace any acting action;
            ``"expert"``: only the actions the expert was to take (DART's form: the noise
            fades with ``beta``).
        max_grad_norm: clip the gradient norm to this value (``None``: no clipping).
        lr_schedule: a callable ``frames -> factor`` (e.g. :class:`LRDecay`): before each
            optimizer step every parameter group's learning rate is set to the rate it was
            built with times the factor at the frames trained on so far (a resumed run
            continues the schedule from its counters); ``None``: a constant rate (the paper).
        validator: callable ``policy -> {"success": .., "accuracy": ..}`` (e.g.
            :class:`GreedyValidation`), run every ``validate_every`` frames and at the end.
        validate_every: frames between validations (``None``: only at the end).
        stop_at: end training at the first validation whose result reaches every one of
            these values (e.g. ``{"success_cul_de_sac": 0.95}``); ``None``: train to
            ``total_frames``. :attr:`target_reached` then holds that validation's frames
            and wall time, and ``stop_reason`` is ``"target"``.
        clock_start: the ``time.perf_counter()`` value that wall times count from (the
            ``val/wall_s`` scalar, :attr:`target_reached`); ``None``: this trainer's
            construction. A recipe passes its process start.
        checkpoint_dir: where ``last.pt`` and ``best.pt`` go (``None``: no checkpoints).
        config: plain mapping stored in checkpoints; ``config["model"]`` holds the
            ``make_policy`` kwargs so :func:`~memnav_rl.trainers.load_policy` works.
        logger: a TorchRL logger (``CSVLogger``, ``TensorboardLogger``, ``WandbLogger``).
        log_every: updates between scalar logs.
        progress_bar: show a tqdm bar over total frames.
        seed: seed of the collector's environments and of this process.
        num_threads: torch threads of the learner process (``None``: leave as is). One
            thread per process is fastest when workers share a few cores.
        collector_kwargs: extra keyword arguments for the TorchRL collector.
        keep_full_state: store the recurrent state of every step in the collected windows
            (TorchRL's ``Collector``: 172 KiB per frame for the default DNC). The default,
            ``False``, stores only the state at each window's start, all the update reads
            (:class:`~memnav_rl.modules.WindowStateCollector`); the numbers are the same.
        backend: where the workers run: ``"local"`` (processes on this machine, the
            default), ``"ray"`` (Ray actors) or ``"distributed"`` (torch.distributed ranks),
            or a :class:`~memnav_rl.trainers.CollectorBackend`
            (:mod:`memnav_rl.trainers.backends`).
        backend_options: keyword arguments of the backend (e.g. ``{"address": "auto"}``
            for Ray, ``{"launcher": "submitit"}`` for torch.distributed).

    Counters (``trainer.counters``, saved in checkpoints): ``frames``, ``updates`` (the
    global update counter ``J``), ``episodes``, ``successes``, ``validations``,
    ``best_success``, ``best_accuracy``.

    Every validation is logged with ``val/wall_s``, the seconds since ``clock_start``.

    Interruptions: inside ``with trainer:`` (and in :meth:`train`), ``SIGINT`` and
    ``SIGTERM`` raise :class:`TrainingInterrupted` in the learner (never in the middle of
    an update, which finishes first), and a failed worker raises :class:`WorkerError`.
    On either, leaving the block writes ``last.pt`` (atomically) with the state of the
    last completed update, shuts the workers down, and sets ``stop_reason``
    (``"SIGINT"``, ``"SIGTERM"`` or ``"worker"``) and ``stop_checkpoint`` (the path
    written, or ``None`` without ``checkpoint_dir``); the exception then propagates.
    Worker processes block ``SIGINT`` (a Ctrl-C of the process group reaches the learner
    only, which stops them). Signal handlers are installed from the main thread only.

    >>> import torch
    >>> from tensordict.nn import TensorDictModule
    >>> net = TensorDictModule(torch.nn.Linear(145, 4), ["observation"], ["logits"])
    >>> trainer = AsyncDAgger(net, env_fn=lambda: None, frames_per_batch=20,
    ...                       total_frames=100, mode="single", progress_bar=False)
    >>> trainer.counters["updates"], type(trainer.optimizer).__name__
    (0, 'RMSprop')
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        env_fn: Callable[[], EnvBase],
        *,
        num_workers: int = 2,
        frames_per_batch: int,
        total_frames: int,
        mode: str = "async",
        loss_module: DAggerLoss | None = None,
        optimizer: torch.optim.Optimizer | None = None,
        beta: float | Callable[[int], float] = 0.0,
        noise: float | Callable[[int], float] = 0.0,
        noise_on: str = "all",
        max_grad_norm: float | None = None,
        lr_schedule: Callable[[int], float] | None = None,
        validator: Callable[[TensorDictModuleBase], Mapping[str, float]] | None = None,
        validate_every: int | None = None,
        stop_at: Mapping[str, float] | None = None,
        clock_start: float | None = None,
        checkpoint_dir: str | os.PathLike | None = None,
        config: Mapping[str, Any] | None = None,
        logger: Any = None,
        log_every: int = 10,
        progress_bar: bool = True,
        seed: int | None = 0,
        num_threads: int | None = 1,
        collector_kwargs: Mapping[str, Any] | None = None,
        keep_full_state: bool = False,
        backend: str | CollectorBackend = "local",
        backend_options: Mapping[str, Any] | None = None,
    ) -> None:
        if not isinstance(policy, nn.Module):
            raise TypeError(f"policy must be a TensorDictModule, got {type(policy).__name__}")
        if not callable(env_fn):
            raise TypeError(f"env_fn must be callable, got {type(env_fn).__name__}")
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
        backend = make_backend(backend, **dict(backend_options or {}))
        if backend.remote and mode == "single":
            raise ValueError(
                f"mode='single' runs in this process, so it needs backend='local', "
                f"got backend={backend.name!r} (use mode='async' or 'sync')"
            )
        for name, value in (("frames_per_batch", frames_per_batch), ("total_frames", total_frames)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if not isinstance(num_workers, int) or num_workers < 1:
            raise ValueError(f"num_workers must be a positive int, got {num_workers!r}")
        if not (callable(beta) or isinstance(beta, (int, float))):
            raise TypeError(f"beta must be a float or a callable frames -> float, got {beta!r}")
        if not callable(beta):
            _check_beta(float(beta), 0)
        if not (callable(noise) or isinstance(noise, (int, float))):
            raise TypeError(f"noise must be a float or a callable frames -> float, got {noise!r}")
        if max_grad_norm is not None and not max_grad_norm > 0:
            raise ValueError(f"max_grad_norm must be > 0 or None, got {max_grad_norm!r}")
        if lr_schedule is not None and not callable(lr_schedule):
            raise TypeError(f"lr_schedule must be a callable frames -> factor or None, got {lr_schedule!r}")
        if validate_every is not None and validate_every < 1:
            raise ValueError(f"validate_every must be a positive int or None, got {validate_every!r}")
        if log_every < 1:
            raise ValueError(f"log_every must be a positive int, got {log_every!r}")
        if stop_at is not None:
            if not isinstance(stop_at, Mapping) or not stop_at:
                raise ValueError(
                    f"stop_at must be a non-empty mapping validation key -> value, got {stop_at!r}"
                )
            if validator is None:
                raise ValueError("stop_at needs a validator: it is checked at each validation")
            stop_at = {str(k): float(v) for k, v in stop_at.items()}

        self.policy = policy
        self.env_fn = env_fn
        self.num_workers = num_workers if mode != "single" else 1
        self.frames_per_batch = frames_per_batch
        self.total_frames = total_frames
        self.mode = mode
        self.loss_module = loss_module if loss_module is not None else DAggerLoss(policy)
        self.optimizer = (
            optimizer
            if optimizer is not None
            else torch.optim.RMSprop(policy.parameters(), lr=1e-4)
        )
        self.beta = beta
        self.noise = noise
        self.max_grad_norm = max_grad_norm
        self.lr_schedule = lr_schedule
        # the rates the optimizer was built with: the schedule's factor multiplies these
        self._base_lrs = [float(g["lr"]) for g in self.optimizer.param_groups]
        self.validator = validator
        self.validate_every = validate_every
        self.stop_at: dict[str, float] | None = stop_at
        self.clock_start = time.perf_counter() if clock_start is None else float(clock_start)
        #: ``{"frames", "updates", "wall_s", **validation}`` of the validation that reached
        #: ``stop_at`` (``None`` until one does).
        self.target_reached: dict[str, float] | None = None
        self.checkpoint_dir = Path(checkpoint_dir) if checkpoint_dir is not None else None
        self.config = dict(config) if config is not None else {}
        self.logger = logger
        self.log_every = log_every
        self.progress_bar = progress_bar
        self.seed = seed
        if num_threads is not None and (not isinstance(num_threads, int) or num_threads < 1):
            raise ValueError(f"num_threads must be a positive int or None, got {num_threads!r}")
        self.num_threads = num_threads
        self.collector_kwargs = dict(collector_kwargs or {})
        self.keep_full_state = bool(keep_full_state)
        self.backend = backend
        self.counters: dict[str, float] = {
            "frames": 0,
            "updates": 0,
            "episodes": 0,
            "successes": 0,
            "validations": 0,
            "best_success": -1.0,
            "best_accuracy": -1.0,
        }
        self.history: list[dict[str, float]] = []
        self.last_validation: dict[str, float] = {}
        # The acting copy is separate from the learner: the workers receive it whole.
        keys = getattr(self.loss_module, "tensor_keys", None)  # the label the loss fits
        self._learner_actor = ExpertMixing(
            policy, beta=self._beta_now(), noise=self._noise_now(), noise_on=noise_on,
            mark_noise=callable(noise) or float(noise) > 0,
            expert_key=getattr(keys, "expert_action", "expert_action"),
        )
        self.collector = None
        self._error_dir: str | None = None
        self._pbar = None
        self._next_validation = validate_every
        self._t_start = None
        self._frames_at_start = 0
        # stop signals and interruption saves (see the class docstring)
        self._signals = _StopSignals()
        self.stop_reason: str | None = None
        self.stop_checkpoint: Path | None = None
        # CSV logs: per scalar, the last step already on disk (resume skips up to it)
        self._logged_until: dict[str, int] = {}
        self._validated_at: int | None = None  # updates at the last validation

    # ----------------------------------------------------------------- set-up / teardown
    def _beta_now(self) -> float:
        frames = int(self.counters["frames"]) if hasattr(self, "counters") else 0
        if callable(self.beta):
            return _check_beta(self.beta(frames), frames)
        return float(self.beta)

    def _noise_now(self) -> float:
        if not callable(self.noise):
            return float(self.noise)
        frames = int(self.counters["frames"]) if hasattr(self, "counters") else 0
        value = self.noise(frames)
        try:
            return _check_noise(value)
        except ValueError:
            raise ValueError(
                f"the noise schedule returned {value} at frames={frames}; expected [0, 1]"
            ) from None

    def _remaining_frames(self) -> int:
        left = self.total_frames - int(self.counters["frames"])
        # the collector needs a multiple of frames_per_batch
        return max(0, math.ceil(left / self.frames_per_batch) * self.frames_per_batch)

    def start(self) -> AsyncDAgger:
        """Start the collector (worker processes) for the remaining frames."""
        if self.collector is not None:
            return self
        remaining = self._remaining_frames()
        if remaining == 0:
            return self
        if self.checkpoint_dir is not None:
            ensure_writable_dir(self.checkpoint_dir, "checkpoint_dir")
            remove_stale_temps(self.checkpoint_dir)
        _remove_stale_error_dirs()
        if self.num_threads is not None:
            torch.set_num_threads(self.num_threads)
        if self.seed is not None:
            torch.manual_seed(self.seed + int(self.counters["updates"]))
        self._learner_actor.beta.fill_(self._beta_now())
        self._learner_actor.noise.fill_(self._noise_now())
        self._learner_actor.version.fill_(int(self.counters["updates"]))
        acting = copy.deepcopy(self._learner_actor)
        for p in acting.parameters():
            p.requires_grad_(False)
        self._error_dir = tempfile.mkdtemp(prefix=f"{_ERROR_DIR_PREFIX}{os.getpid()}_")
        # a worker's traceback file is read here: only where workers share this /tmp
        reports = getattr(self.backend, "shares_tmp", True)
        common = {
            "frames_per_batch": self.frames_per_batch,
            "total_frames": remaining,
            "exploration_type": ExplorationType.RANDOM,
            "auto_register_policy_transforms": True,
        }
        common.update(self.collector_kwargs)
        if not self.keep_full_state:
            common.setdefault("collector_class", WindowStateCollector)
        # a WindowStateCollector holds the recurrent state itself: no primer on the env
        held = isinstance(common.get("collector_class"), type) and issubclass(
            common["collector_class"], WindowStateCollector
        )
        make_env = _EnvMaker(
            self.env_fn, self.policy, self._error_dir if reports else None, primer=not held
        )
        if self.mode == "sync":
            common["frames_per_batch"] = self.frames_per_batch * self.num_workers
            common["total_frames"] = (
                math.ceil(remaining / common["frames_per_batch"]) * common["frames_per_batch"]
            )
        # The workers block SIGINT from birth, so a Ctrl-C of the process group reaches
        # the learner only; a stop signal arriving meanwhile is raised once the collector
        # exists and can be shut down.
        with self._signals.deferred():
            try:
                with _children_block_sigint():
                    collector = self.backend.make_collector(
                        make_env,
                        acting,
                        num_workers=self.num_workers,
                        mode=self.mode,
                        seed=None if self.seed is None
                        else self.seed + 1000 * int(self.counters["updates"]),
                        num_threads=self.num_threads,
                        collector_kwargs=common,
                    )
            except BaseException:  # no collector: nothing will call shutdown for this folder
                shutil.rmtree(self._error_dir, ignore_errors=True)
                self._error_dir = None
                raise
            self.collector = collector
        self._t_start = time.perf_counter()
        self._frames_at_start = int(self.counters["frames"])
        if self.progress_bar:
            from tqdm import tqdm

            self._pbar = tqdm(
                total=self.total_frames, initial=int(self.counters["frames"]), unit="frame"
            )
        return self

    def shutdown(self) -> None:
        """Stop the workers (always safe to call), close the progress bar."""
        collector, self.collector = self.collector, None
        try:
            if collector is not None:
                self.backend.shutdown(collector)
        finally:  # a backend that fails to stop still leaves no temp folder behind
            if self._error_dir is not None:
                shutil.rmtree(self._error_dir, ignore_errors=True)
                self._error_dir = None
            if self._pbar is not None:
                self._pbar.close()
                self._pbar = None

    def __enter__(self) -> AsyncDAgger:
        self.stop_reason, self.stop_checkpoint = None, None
        self._signals.clear()
        self._signals.install()
        try:
            return self.start()
        except BaseException as err:
            self.__exit__(type(err), err, err.__traceback__)
            raise

    def __exit__(self, exc_type, exc, tb) -> None:
        """Shut the workers down; after a stop signal or a worker failure, save ``last.pt``
        first (the exception propagates)."""
        self._signals.stopping = True  # further signals are ignored while cleaning up
        try:
            reason = None
            if self._signals.received is not None:
                reason = signal.Signals(self._signals.received).name
            elif isinstance(exc, TrainingInterrupted):
                reason = signal.Signals(exc.signum).name
            elif isinstance(exc, KeyboardInterrupt):
                reason = "SIGINT"
            elif isinstance(exc, WorkerError):
                reason = "worker"
            if reason is not None:
                self.stop_reason = reason
                try:
                    self.stop_checkpoint = self.save("last.pt")
                finally:
                    self.shutdown()
            else:
                self.shutdown()
        finally:
            self._signals.restore()
            self._signals.stopping = False

    # ----------------------------------------------------------------- Algorithm 1 steps
    def collect(self) -> Iterator[TensorDictBase]:
        """Windows ``[B, T]`` of the learners' latest steps, labelled by the expert."""
        if self.collector is None:
            self.start()
        if self.collector is None:
            return
        for batch in self._guarded(self.collector):
            if self.mode == "sync":
                batch = batch.reshape(-1, batch.shape[-1])
            yield batch
            if int(self.counters["frames"]) >= self.total_frames:
                break

    def _guarded(self, collector) -> Iterator[TensorDictBase]:
        """Iterate the collector; a failed worker raises with its own traceback."""
        iterator = iter(collector)
        while True:
            try:
                batch = next(iterator)
            except StopIteration:
                return
            except Exception as err:
                reports = sorted(Path(self._error_dir).glob("worker-*.txt")) if self._error_dir else []
                if reports:
                    text = "\n".join(f"--- {p.stem} ---\n{p.read_text()}" for p in reports)
                    raise WorkerError(
                        f"a DAgger worker failed ({err}); its traceback:\n{text}"
                    ) from err
                raise WorkerError(f"a DAgger worker failed: {type(err).__name__}: {err}") from err
            yield batch

    @_uninterrupted
    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One update of ``theta`` from one window: d theta = grad H, then RMSProp.

        Returns the window's scalars (losses, accuracy against the expert, episodes that
        ended in it and their successes, policy lag).
        """
        self.policy.train()
        losses = self.loss_module(batch)
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        grad_norm = float("nan")
        if self.max_grad_norm is not None:
            grad_norm = float(
                nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            )
        lr = self._set_lr()
        self.optimizer.step()
        frames = int(batch.numel())
        done = batch.get(("next", "done")).reshape(batch.shape)
        reward = batch.get(("next", "reward")).reshape(batch.shape)
        episodes = int(done.sum())
        successes = int((done & (reward > 0)).sum())
        self.counters["frames"] += frames
        self.counters["updates"] += 1
        self.counters["episodes"] += episodes
        self.counters["successes"] += successes
        out = {
            "loss_objective": float(losses["loss_objective"].detach()),
            "loss_l2": float(losses["loss_l2"].detach()),
            "accuracy": float(losses["accuracy"]),
            "episodes": float(episodes),
            "successes": float(successes),
            "grad_norm": grad_norm,
            "beta": float(self._learner_actor.beta),
            "lr": lr,
        }
        version = batch.get("policy_version", default=None)
        if version is not None:
            out["policy_version"] = float(version.max())
            out["policy_lag"] = float(self.counters["updates"] - 1 - version.float().mean())
        expert_acted = batch.get("expert_acted", default=None)
        if expert_acted is not None:
            out["expert_acted"] = float(expert_acted.float().mean())
        return out

    def _set_lr(self) -> float:
        """Apply ``lr_schedule`` at the frames trained on so far; the first group's rate."""
        if self.lr_schedule is not None:
            frames = int(self.counters["frames"])
            factor = self.lr_schedule(frames)
            if isinstance(factor, bool) or not isinstance(factor, (int, float)) or not factor >= 0:
                raise ValueError(f"lr_schedule returned {factor!r} at frames={frames}; expected a factor >= 0")
            for group, base in zip(self.optimizer.param_groups, self._base_lrs, strict=True):
                group["lr"] = base * float(factor)
        return float(self.optimizer.param_groups[0]["lr"])

    def push_weights(self) -> None:
        """Send the learner's ``theta`` (and the current beta, noise, version) to every worker."""
        self._learner_actor.beta.fill_(self._beta_now())
        self._learner_actor.noise.fill_(self._noise_now())
        self._learner_actor.version.fill_(int(self.counters["updates"]))
        if self.collector is not None:
            self.backend.push_weights(self.collector, self._acting_weights())

    def _acting_weights(self) -> TensorDictBase:
        """``TensorDict.from_module(acting).data`` of the learner's acting copy, built once.

        Its leaves are detached views of the parameters and buffers, which the optimizer
        and ``fill_`` update in place, so the same tensordict holds the current weights at
        every push; it is built again only when a tensor was replaced (e.g. ``.to()`` or a
        new parameter), found by the tensors' identities and storage addresses.
        """
        actor = self._learner_actor
        tensors = [*actor.parameters(), *actor.buffers()]
        stamp = [(id(t), t.data_ptr()) for t in tensors]
        cached = getattr(self, "_weights_cache", None)
        if cached is None or cached[0] != stamp:
            from tensordict import TensorDict

            cached = self._weights_cache = (stamp, TensorDict.from_module(actor).data)
        return cached[1]

    def log(self, metrics: Mapping[str, float]) -> dict[str, float] | None:
        """Record the update's scalars; validate and checkpoint when due.

        Returns the validation result when one ran, else ``None``.
        """
        frames = int(self.counters["frames"])
        updates = int(self.counters["updates"])
        self.history.append({"frames": frames, "updates": updates, **metrics})
        if self._pbar is not None:
            self._pbar.update(frames - self._pbar.n)
        if self.logger is not None and updates % self.log_every == 0:
            window = self.history[-self.log_every :]
            for key in ("loss_objective", "loss_l2", "accuracy", "policy_lag", "beta", "lr"):
                vals = [h[key] for h in window if key in h]
                if vals:
                    self._log_scalar(f"train/{key}", sum(vals) / len(vals), frames)
            eps = sum(h["episodes"] for h in window)
            if eps:
                succ = sum(h["successes"] for h in window)
                self._log_scalar("train/episode_success", succ / eps, frames)
            self._log_scalar("train/fps", self.frames_per_second(), frames)
        if self._pbar is not None and updates % self.log_every == 0:
            window = self.history[-self.log_every :]
            acc = sum(h["accuracy"] for h in window) / len(window)
            loss = sum(h["loss_objective"] for h in window) / len(window)
            postfix = {"loss": f"{loss:.3f}", "acc": f"{acc:.3f}"}
            if self.last_validation:
                postfix["val_success"] = f"{self.last_validation['success']:.2f}"
            self._pbar.set_postfix(postfix)
        if (
            self.validator is not None
            and self._next_validation is not None
            and frames >= self._next_validation
        ):
            while self._next_validation <= frames:
                self._next_validation += self.validate_every
            return self.validate()
        return None

    def frames_per_second(self) -> float:
        """Training frames per second since :meth:`start` (wall clock)."""
        if self._t_start is None:
            return 0.0
        elapsed = time.perf_counter() - self._t_start
        return (int(self.counters["frames"]) - self._frames_at_start) / max(elapsed, 1e-9)

    def validate(self) -> dict[str, float]:
        """Run the validator, log it, save ``last.pt`` and (if better) ``best.pt``.

        Right after a validation with no update since (the final validation of a run
        whose last update was validated), the validator is not run again: its result is
        returned and only ``last.pt`` is written.
        """
        result: dict[str, float] = {}
        if self.last_validation and self._validated_at == int(self.counters["updates"]):
            self.save("last.pt")
            return dict(self.last_validation)
        if self.validator is not None:
            result = {k: float(v) for k, v in self.validator(self.policy).items()}
            self.counters["validations"] += 1
            self.last_validation = result
            self._validated_at = int(self.counters["updates"])
            frames = int(self.counters["frames"])
            wall_s = time.perf_counter() - self.clock_start
            if self.logger is not None:
                for key, value in result.items():
                    self._log_scalar(f"val/{key}", value, frames)
                self._log_scalar("val/wall_s", wall_s, frames)
            if self.target_reached is None and self._reaches_target(result):
                self.target_reached = {
                    "frames": float(frames),
                    "updates": self.counters["updates"],
                    "wall_s": wall_s,
                    **result,
                }
            better = (result.get("success", 0.0), result.get("accuracy", 0.0)) > (
                self.counters["best_success"],
                self.counters["best_accuracy"],
            )
            if better:
                with self._signals.deferred():  # the best counters and best.pt change together
                    previous = (self.counters["best_success"], self.counters["best_accuracy"])
                    self.counters["best_success"] = result.get("success", 0.0)
                    self.counters["best_accuracy"] = result.get("accuracy", 0.0)
                    try:
                        self.save("best.pt")
                    except BaseException:
                        self.counters["best_success"], self.counters["best_accuracy"] = previous
                        raise
        self.save("last.pt")
        return result

    def _reaches_target(self, result: Mapping[str, float]) -> bool:
        if self.stop_at is None:
            return False
        missing = sorted(set(self.stop_at) - set(result))
        if missing:
            raise KeyError(
                f"stop_at names {missing}, which the validator does not report "
                f"(it reports {sorted(result)})"
            )
        return all(result[k] >= v for k, v in self.stop_at.items())

    def _log_scalar(self, name: str, value: float, step: int) -> None:
        """``logger.log_scalar``, except for steps a resumed CSV log already holds."""
        if step <= self._logged_until.get(name, -1):
            return
        self.logger.log_scalar(name, value, step=step)

    # ----------------------------------------------------------------- whole loop
    def train(self) -> dict[str, float]:
        """Run Algorithm 1 to ``total_frames``; return the final counters and validation."""
        with self:  # SIGINT, SIGTERM, a failed worker: last.pt is written, workers stopped
            for batch in self.collect():  # each learner's latest j_max steps
                metrics = self.update(batch)  # accumulate d theta, asynchronous update, J += 1
                self.push_weights()  # the global theta reaches every learner
                self.log(metrics)
                if self.target_reached is not None:  # stop_at reached: a policy that works
                    self.stop_reason = "target"
                    break
            self.shutdown()
            if self.validator is not None or self.checkpoint_dir is not None:
                self.validate()
        return {**self.counters, **{f"val_{k}": v for k, v in self.last_validation.items()}}

    # ----------------------------------------------------------------- checkpoints
    def checkpoint_path(self, name: str) -> Path | None:
        """``checkpoint_dir / name`` (``None`` without a checkpoint folder)."""
        return None if self.checkpoint_dir is None else self.checkpoint_dir / name

    def save(self, name: str = "last.pt") -> Path | None:
        """Save model, optimizer, config and counters to ``checkpoint_dir / name``."""
        path = self.checkpoint_path(name)
        if path is None:
            return None
        return save_checkpoint(path, self.policy, self.optimizer, self.config, self.counters)

    def resume(self, path: str | os.PathLike) -> dict[str, Any]:
        """Continue from a checkpoint: weights, optimizer state and counters.

        Call before :meth:`start` / :meth:`train`; training goes on to ``total_frames``.
        The optimizer must be of the checkpoint's kind (else ``ValueError``, before any
        worker starts); its hyperparameters (``lr``, ...) are the ones it was built with,
        and those that differ from the checkpoint's are listed in the returned
        ``ckpt["optimizer_changes"]``. A ``CSVLogger``'s files are cut back to the rows
        of steps up to the checkpoint's frames (rows written after it belong to the run
        that was abandoned), and steps already on disk are not written again.
        """
        if self.collector is not None:
            raise RuntimeError("resume() must be called before start(): the workers are running")
        arch = (self.config.get("model") or {}).get("arch") if self.config else None
        ckpt = restore_checkpoint(path, self.policy, self.optimizer, arch=arch)
        for key, value in ckpt["counters"].items():
            if key in self.counters:
                self.counters[key] = value
        if self.validate_every is not None:
            frames = int(self.counters["frames"])
            self._next_validation = (frames // self.validate_every + 1) * self.validate_every
        self._logged_until = _trim_csv_logs(self.logger, int(self.counters["frames"]))
        return ckpt


def _trim_csv_logs(logger: Any, frames: int) -> dict[str, int]:
    """Cut a ``CSVLogger``'s scalar files back to the rows of steps <= ``frames``.

    TorchRL's CSV logger appends ``step,value`` lines to ``scalars/<name>.csv``; a resumed
    run would otherwise add a second row for the steps it repeats. Returns, per scalar
    name, the last step left on disk. Other loggers are left alone (empty dict).
    """
    from torchrl.record.loggers.csv import CSVLogger

    if not isinstance(logger, CSVLogger):
        return {}
    experiment = logger.experiment
    root = Path(experiment.log_dir) / "scalars"
    last: dict[str, int] = {}
    for path in sorted(root.rglob("*.csv")) if root.is_dir() else []:
        kept = []
        lines = path.read_text().splitlines()
        for line in lines:
            try:
                step = int(float(line.split(",", 1)[0]))
            except ValueError:
                continue
            if step <= frames:
                kept.append(line)
                last_step = step
        name = path.relative_to(root).with_suffix("").as_posix()
        if kept:
            last[name] = last_step
        if len(kept) != len(lines):
            handle = experiment.files.pop(str(path), None)
            if handle is not None:
                handle.close()
            tmp = path.with_name(path.name + ".tmp")
            tmp.write_text("".join(f"{line}\n" for line in kept))
            os.replace(tmp, path)
    return last
