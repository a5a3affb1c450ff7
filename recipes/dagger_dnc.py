"""Train a navigation policy with asynchronous DAgger (paper §V, Algorithm 1).

    python recipes/dagger_dnc.py                          # small default: regularized DNC
    python recipes/dagger_dnc.py model.arch=lstm          # ff | lstm | dnc | dnc_reg
    python recipes/dagger_dnc.py preset=paper             # the paper's settings (long)
    python recipes/dagger_dnc.py +resume=runs/dagger_dnc_reg/checkpoints/last.pt
    python recipes/dagger_dnc.py env=se2                  # the SE(2) robot, motion primitives
    python recipes/dagger_dnc.py env=se2 env.action=continuous   # (v, omega), Gaussian NLL

At the end the best checkpoint is evaluated on the interpolation maps and the paper-style
table (Success %, Class. Acc %, A* Ratio per map type) is printed, with the paths of the
checkpoints and logs.

Stopping: Ctrl-C (``SIGINT``), ``SIGTERM`` or a failed worker process writes
``checkpoints/last.pt`` with the last completed update, stops the workers, prints one line
``resume with: python recipes/dagger_dnc.py <the same overrides> +resume=<last.pt>`` on
stderr and exits with 130 (SIGINT), 143 (SIGTERM) or 1 (worker failure). An output folder
that cannot be written, or a checkpoint that cannot be resumed (another optimizer, another
architecture, NaN weights), is refused before any work with a one-line error and exit
code 2. A changed ``optim.lr`` (or other optimizer setting) on resume is applied, and said;
so is an L2 setting (``loss.l2_lambda``, ``l2_norm``, ``l2_group``) of a policy with an L2
group that differs from the checkpoint's, with the override that keeps the checkpoint's value.
A config value the recipe cannot run with (``env.seed=abc``, ``model.arch=foo``) is refused
the same way, before any work: one line naming the key, the value and what is accepted,
exit code 2; ``HYDRA_FULL_ERROR=1`` shows the traceback instead.

The ``env`` config group picks the env's builder module once (:data:`ENVS`): the same
functions (``make_env``, ``make_validator``, ``make_evaluator``, ...) for every robot.
"""

from __future__ import annotations

import os
import shlex
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import NoReturn

import worker_server  # recipes/worker_server.py: the standard library only

if __name__ == "__main__":
    worker_server.start(sys.argv[1:])  # before the heavy imports below, so they overlap

import hydra
import se2_utils  # recipes/se2_utils.py: the env=se2 builders
import torch
import utils  # recipes/utils.py: the builders (the script's folder is on sys.path)
from omegaconf import DictConfig, OmegaConf

from memnav_rl.trainers import (
    AsyncDAgger,
    WorkerError,
    ensure_writable_dir,
    load_policy,
    make_backend,
)

_PROCESS_START = utils.process_start()  # wall times count from here (interpreter start-up included)
EXIT_CODES = {"SIGINT": 130, "SIGTERM": 143, "worker": 1}
#: The builder module of each ``env`` config group (``config/env/<name>.yaml``'s ``name``).
ENVS: dict[str, ModuleType] = {"grid": utils, "se2": se2_utils}


def _fail(message: str, err: BaseException | None = None) -> NoReturn:
    """One line on stderr and exit code 2; with ``HYDRA_FULL_ERROR=1``, ``err`` is raised
    instead, so Hydra prints its whole traceback."""
    if err is not None and os.environ.get("HYDRA_FULL_ERROR") == "1":
        raise err
    print(f"dagger_dnc.py: error: {message}", file=sys.stderr)
    sys.exit(2)


def _checked(cfg: DictConfig) -> ModuleType:
    """The env's builder module, once every config value has been checked."""
    try:
        env = ENVS[utils.check_choice("env.name", cfg.env.get("name", "grid"), tuple(ENVS))]
        utils.check_config(cfg)
        env.check_env(cfg.env)
        env.loss_kwargs(cfg.env, cfg.loss)  # loss.continuous fits the head env.* picks
    except utils.ConfigError as err:
        _fail(str(err), err)
    return env


def _resume_command(last: Path) -> str:
    """This run's command line with ``+resume=<last>`` in place of any earlier resume."""
    try:
        from hydra.core.hydra_config import HydraConfig

        overrides = list(HydraConfig.get().overrides.task)
    except ValueError:  # not started by Hydra
        overrides = []
    kept = [o for o in overrides if o.lstrip("+~").split("=", 1)[0] != "resume"]
    return shlex.join(["python", sys.argv[0], *kept, f"+resume={last}"])


def _backend_options(collector: DictConfig) -> dict:
    """The options of ``collector.backend``'s section (``collector.ray``, ``.distributed``)."""
    name = collector.get("backend", "local")
    section = OmegaConf.to_container(collector.get(name) or {}, resolve=True) if name in (
        "ray", "distributed") else {}
    if name == "distributed" and "slurm" in section:
        slurm = section.pop("slurm")
        section["slurm_kwargs"] = slurm or None
    return section


def _make_trainer(cfg: DictConfig, env: ModuleType, run_dir: Path) -> AsyncDAgger:
    """Algorithm 1's pieces: the global parameters theta (the policy), the loss and its
    optimizer, the learners' envs on the workers, the validator and the logger."""
    config = OmegaConf.to_container(cfg, resolve=True)
    try:  # settings that clash (l2_group=lstm on an FF, decoupled decay with RMSProp): one line
        policy = utils.make_policy({**cfg.model, **env.policy_kwargs(cfg.env)})
        loss, group, weight_decay = utils.make_loss(
            policy, cfg.loss, **env.loss_kwargs(cfg.env, cfg.loss), label_key=env.label_key(cfg.env)
        )
        optimizer = utils.make_optimizer(policy, cfg.optim, decay_params=group, weight_decay=weight_decay)
    except ValueError as err:
        _fail(str(err), err)
    config["model"] = dict(policy.config)
    try:  # ray not installed, or bad backend options: one line, before any work
        backend = make_backend(cfg.collector.get("backend", "local"), **_backend_options(cfg.collector))
    except (ValueError, ImportError) as err:
        _fail(f"collector.backend: {err}", err)
    return AsyncDAgger(
        policy,
        env.make_env(cfg.env),
        num_workers=cfg.collector.num_workers,
        frames_per_batch=cfg.env.envs_per_worker * cfg.collector.window,  # B learners x j_max steps
        total_frames=cfg.collector.total_frames,
        mode=cfg.collector.mode,
        backend=backend,
        loss_module=loss,
        optimizer=optimizer,
        beta=utils.make_schedule(cfg.loss.beta),
        noise=utils.make_schedule(cfg.loss.get("noise")),
        noise_on=str(cfg.loss.get("noise_on", "all")),
        max_grad_norm=cfg.optim.max_grad_norm,
        lr_schedule=utils.make_lr_schedule(cfg.optim, cfg.collector.total_frames),
        validator=env.make_validator(cfg.env),
        validate_every=cfg.logger.validate_every,
        stop_at=_target(cfg),
        clock_start=_PROCESS_START,
        checkpoint_dir=run_dir / "checkpoints",
        config=config,
        logger=utils.make_logger(cfg.logger, "logs", str(run_dir)),
        log_every=cfg.logger.log_every,
        progress_bar=cfg.logger.progress_bar,
        seed=cfg.env.seed,
    )


def _target(cfg: DictConfig) -> dict[str, float] | None:
    """``{target.key: target.success}``, or ``None`` to train to ``total_frames``."""
    target = cfg.get("target") or {}
    if target.get("success") is None:
        return None
    return {str(target.get("key", "success")): float(target.success)}


def _resume(trainer: AsyncDAgger, cfg: DictConfig) -> None:
    """Continue from ``+resume=<checkpoint>``, saying what differs from the checkpoint."""
    try:  # refused before any worker starts: another optimizer, arch, NaN weights, ...
        ckpt = trainer.resume(cfg.resume)
    except (ValueError, FileNotFoundError) as err:
        _fail(f"cannot resume from +resume={cfg.resume}: {err}", err)
    for change in ckpt["optimizer_changes"]:
        print(f"resume: optimizer {change['key']} = {change['applied']!r} applied "
              f"(the checkpoint had {change['checkpoint']!r})")
    # archs without an L2 group ignore the loss.l2_* settings: nothing to say for them
    has_group = bool(utils.l2_group(trainer.policy, str(cfg.loss.get("l2_group", "auto"))))
    saved_loss = (ckpt.get("config") or {}).get("loss") or {} if has_group else {}
    for key in ("l2_lambda", "l2_norm", "l2_group"):  # a default may have moved since
        if key in saved_loss and saved_loss[key] != cfg.loss.get(key):
            print(f"resume: loss.{key} = {cfg.loss.get(key)!r} applied (the checkpoint had "
                  f"{saved_loss[key]!r}; pass loss.{key}={saved_loss[key]} to keep it)")


def _stop(trainer: AsyncDAgger, err: BaseException) -> NoReturn:
    """A stop signal or a failed worker: say where the run stopped and how to resume it."""
    if trainer.stop_reason == "worker":
        print(f"\n{err}", file=sys.stderr)
    frames = int(trainer.counters["frames"])
    where = trainer.stop_checkpoint
    print(f"dagger_dnc.py: stopped by {trainer.stop_reason} at {frames:,} frames "
          f"({int(trainer.counters['updates']):,} updates); "
          + (f"resume with: {_resume_command(where)}" if where else "no checkpoint written"),
          file=sys.stderr, flush=True)
    sys.exit(EXIT_CODES[trainer.stop_reason])


def _evaluate(cfg: DictConfig, env: ModuleType, run_dir: Path) -> None:
    """The best checkpoint on ``eval.set``: the paper-style table, and its episodes on disk."""
    try:
        policy, _ = load_policy(run_dir / "checkpoints" / "best.pt")
        result = env.make_evaluator(cfg.env, cfg.eval.set)(policy, label=cfg.model.arch)
    except KeyboardInterrupt:
        print(f"\ndagger_dnc.py: final evaluation interrupted; training is complete "
              f"(checkpoints in {run_dir / 'checkpoints'})", file=sys.stderr)
        sys.exit(130)
    print(f"\n{cfg.model.arch} on the {cfg.eval.set} maps (best checkpoint):\n")
    print(result.to_markdown())
    print(f"\nepisodes:    {env.save_result(result, run_dir / f'eval_{cfg.eval.set}')}")


@hydra.main(version_base="1.3", config_path="config", config_name="dagger_dnc")
def main(cfg: DictConfig) -> None:
    t0 = time.perf_counter()
    env = _checked(cfg)  # env=grid | se2: its builders; every value checked before any work
    torch.manual_seed(cfg.env.seed)
    run_dir = Path(cfg.logger.log_dir).absolute() / (cfg.logger.exp_name or f"dagger_{cfg.model.arch}")
    try:  # fail now, not at the first validation, if the outputs cannot be written
        ensure_writable_dir(run_dir / "checkpoints", "logger.log_dir")
        if cfg.logger.backend:
            ensure_writable_dir(run_dir / "logs", "logger.log_dir")
    except ValueError as err:
        _fail(str(err), err)
    trainer = _make_trainer(cfg, env, run_dir)  # theta; J, the update counter, lives in the trainer
    if cfg.get("resume"):
        _resume(trainer, cfg)
    frames_before = int(trainer.counters["frames"])

    # Algorithm 1, for every learner at once.
    try:
        with trainer:  # starts the workers; on SIGINT, SIGTERM or a worker failure saves last.pt
            for batch in trainer.collect():  # observe q_t, act u_t ~ mu_J, label mu(i_t), j_max steps
                metrics = trainer.update(batch)  # d theta = grad H(mu_J, e_mu); update theta; J += 1
                trainer.push_weights()  # every learner now acts with the new global theta
                trainer.log(metrics)  # scalars, progress bar; validation + checkpoints when due
                if trainer.target_reached is not None:  # target.success reached: a policy that works
                    break
            trainer.shutdown()  # the workers are done
            trainer.validate()  # final validation; writes last.pt (and best.pt if it is the best)
    except (KeyboardInterrupt, WorkerError, SystemError) as err:
        if trainer.stop_reason is None:
            raise
        _stop(trainer, err)

    train_s = time.perf_counter() - t0
    frames_now = int(trainer.counters["frames"]) - frames_before
    print(f"\ntrained {frames_now:,} frames ({int(trainer.counters['frames']):,} in all, "
          f"{int(trainer.counters['updates']):,} updates) in {train_s:.0f} s "
          f"({frames_now / train_s:.0f} frames/s overall)")
    print(f"validation: {trainer.last_validation}")
    if trainer.target_reached is not None:
        reached = trainer.target_reached
        print(f"target:      {cfg.target.key} >= {cfg.target.success:g} reached at "
              f"{int(reached['frames']):,} frames, {reached['wall_s']:.1f} s from process start")
    elif cfg.target.get("success") is not None:
        print(f"target:      {cfg.target.key} >= {cfg.target.success:g} not reached in "
              f"{int(trainer.counters['frames']):,} frames")
    if cfg.eval.enabled:
        _evaluate(cfg, env, run_dir)
    print(f"\ncheckpoints: {run_dir / 'checkpoints'} (best.pt, last.pt)")
    print(f"logs:        {run_dir / 'logs'}")
    print(f"total time:  {time.perf_counter() - _PROCESS_START:.0f} s from process start")


if __name__ == "__main__":
    main()
