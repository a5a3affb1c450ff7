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
"""

from __future__ import annotations

import shlex
import sys
import time
from pathlib import Path
from typing import NoReturn

import hydra
import se2_utils  # recipes/se2_utils.py: the env=se2 builders
import torch
import utils  # recipes/utils.py: the builders (the script's folder is on sys.path)
from omegaconf import DictConfig, OmegaConf

from memnav_rl.objectives import DAggerLoss
from memnav_rl.trainers import (
    AsyncDAgger,
    WorkerError,
    ensure_writable_dir,
    load_policy,
    make_backend,
)

EXIT_CODES = {"SIGINT": 130, "SIGTERM": 143, "worker": 1}


def _fail(message: str) -> NoReturn:
    print(f"dagger_dnc.py: error: {message}", file=sys.stderr)
    sys.exit(2)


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


@hydra.main(version_base="1.3", config_path="config", config_name="dagger_dnc")
def main(cfg: DictConfig) -> None:
    t0 = time.perf_counter()
    torch.manual_seed(cfg.env.seed)
    run_dir = Path(cfg.logger.log_dir).absolute() / (cfg.logger.exp_name or f"dagger_{cfg.model.arch}")
    # Fail now, not at the first validation, if the outputs cannot be written.
    try:
        ensure_writable_dir(run_dir / "checkpoints", "logger.log_dir")
        if cfg.logger.backend:
            ensure_writable_dir(run_dir / "logs", "logger.log_dir")
    except ValueError as err:
        _fail(str(err))
    config = OmegaConf.to_container(cfg, resolve=True)
    se2 = cfg.env.get("name", "grid") == "se2"  # env=se2: SE2NavEnv + SE2Expert

    # Global shared parameters theta: the policy; J, the update counter, lives in the trainer.
    policy = utils.make_policy({**cfg.model, **se2_utils.policy_kwargs(cfg.env)} if se2 else cfg.model)
    config["model"] = dict(policy.config)
    # L2 acts on a group: dnc_reg's own memory/LSTM group (loss.l2_group=auto) or the LSTM
    # layer (l2_group=lstm); archs without a group ignore loss.l2_lambda. l2_norm=decoupled
    # moves the penalty from the loss into the optimizer (AdamW weight decay on the group).
    l2_norm = str(cfg.loss.get("l2_norm", "mean"))
    group = utils.l2_group(policy, str(cfg.loss.get("l2_group", "auto")))
    decoupled = l2_norm == "decoupled"
    objective = se2_utils.loss_kwargs(cfg.env, cfg.loss) if se2 else {}
    loss = DAggerLoss(
        policy,
        l2_lambda=cfg.loss.l2_lambda if group else None,
        l2_params=group or None,
        l2_norm="sum" if decoupled else l2_norm,
        mask_unreachable=cfg.loss.mask_unreachable,
        reduction=cfg.loss.reduction,
        **objective,
    )
    weight_decay = 0.0
    if decoupled and group:
        weight_decay = float(loss.l2_lambda)  # loss.l2_lambda, or the policy's own (null)
        loss = DAggerLoss(
            policy,
            l2_lambda=0.0,
            l2_params=group,
            mask_unreachable=cfg.loss.mask_unreachable,
            reduction=cfg.loss.reduction,
            **objective,
        )
    if se2:  # the label the loss fits (and the expert mixing copies)
        loss.set_keys(expert_action=se2_utils.label_key(cfg.env))
    optimizer = utils.make_optimizer(policy, cfg.optim, decay_params=group, weight_decay=weight_decay)
    window = cfg.collector.window
    try:  # an unknown backend, or ray not installed: one line, before any work
        backend = make_backend(cfg.collector.get("backend", "local"), **_backend_options(cfg.collector))
    except (ValueError, ImportError) as err:
        _fail(f"collector.backend: {err}")
    trainer = AsyncDAgger(
        policy,
        se2_utils.make_env(cfg.env) if se2
        else utils.make_env(cfg.env.train_maps, cfg.env.envs_per_worker, cfg.env.max_steps),
        num_workers=cfg.collector.num_workers,
        frames_per_batch=cfg.env.envs_per_worker * window,  # B learners x j_max steps
        total_frames=cfg.collector.total_frames,
        mode=cfg.collector.mode,
        backend=backend,
        loss_module=loss,
        optimizer=optimizer,
        beta=utils.make_beta(cfg.loss.beta),
        max_grad_norm=cfg.optim.max_grad_norm,
        validator=se2_utils.make_validator(cfg.env) if se2 else utils.make_validator(
            utils.maps_from(cfg.env.val_maps, cfg.env.val_stride), cfg.env.val_max_steps
        ),
        validate_every=cfg.logger.validate_every,
        checkpoint_dir=run_dir / "checkpoints",
        config=config,
        logger=utils.make_logger(cfg.logger, "logs", str(run_dir)),
        log_every=cfg.logger.log_every,
        progress_bar=cfg.logger.progress_bar,
        seed=cfg.env.seed,
    )
    if cfg.get("resume"):
        try:  # refused before any worker starts: another optimizer, arch, NaN weights, ...
            ckpt = trainer.resume(cfg.resume)
        except (ValueError, FileNotFoundError) as err:
            _fail(f"cannot resume from +resume={cfg.resume}: {err}")
        for change in ckpt["optimizer_changes"]:
            print(f"resume: optimizer {change['key']} = {change['applied']!r} applied "
                  f"(the checkpoint had {change['checkpoint']!r})")
        saved_loss = (ckpt.get("config") or {}).get("loss") or {} if group else {}
        for key in ("l2_lambda", "l2_norm", "l2_group"):  # a default may have moved since
            if key in saved_loss and saved_loss[key] != cfg.loss.get(key):
                print(f"resume: loss.{key} = {cfg.loss.get(key)!r} applied (the checkpoint had "
                      f"{saved_loss[key]!r}; pass loss.{key}={saved_loss[key]} to keep it)")
    frames_before = int(trainer.counters["frames"])

    # Algorithm 1, for every learner at once.
    try:
        with trainer:  # starts the workers; on SIGINT, SIGTERM or a worker failure saves last.pt
            for batch in trainer.collect():  # observe q_t, act u_t ~ mu_J, label mu(i_t), j_max steps
                metrics = trainer.update(batch)  # d theta = grad H(mu_J, e_mu); update theta; J += 1
                trainer.push_weights()  # every learner now acts with the new global theta
                trainer.log(metrics)  # scalars, progress bar; validation + checkpoints when due
            trainer.shutdown()  # the workers are done
            trainer.validate()  # final validation; writes last.pt (and best.pt if it is the best)
    except (KeyboardInterrupt, WorkerError, SystemError) as err:
        if trainer.stop_reason is None:
            raise
        if trainer.stop_reason == "worker":
            print(f"\n{err}", file=sys.stderr)
        frames = int(trainer.counters["frames"])
        where = trainer.stop_checkpoint
        print(f"dagger_dnc.py: stopped by {trainer.stop_reason} at {frames:,} frames "
              f"({int(trainer.counters['updates']):,} updates); "
              + (f"resume with: {_resume_command(where)}" if where else "no checkpoint written"),
              file=sys.stderr, flush=True)
        sys.exit(EXIT_CODES[trainer.stop_reason])
    train_s = time.perf_counter() - t0

    frames_now = int(trainer.counters["frames"]) - frames_before
    print(f"\ntrained {frames_now:,} frames ({int(trainer.counters['frames']):,} in all, "
          f"{int(trainer.counters['updates']):,} updates) in {train_s:.0f} s "
          f"({frames_now / train_s:.0f} frames/s overall)")
    print(f"validation: {trainer.last_validation}")
    best = run_dir / "checkpoints" / "best.pt"
    if cfg.eval.enabled:
        try:
            policy_best, _ = load_policy(best)
            evaluator = (
                se2_utils.make_evaluator(cfg.env, cfg.eval.set, cfg.env.get("eval_kind"))
                if se2 else utils.make_evaluator(cfg.eval.set)
            )
            result = evaluator(policy_best, label=cfg.model.arch)
        except KeyboardInterrupt:
            print(f"\ndagger_dnc.py: final evaluation interrupted; training is complete "
                  f"(checkpoints in {run_dir / 'checkpoints'})", file=sys.stderr)
            sys.exit(130)
        print(f"\n{cfg.model.arch} on the {cfg.eval.set} maps (best checkpoint):\n")
        print(result.to_markdown())
        if se2:
            print(f"\nepisodes:    {result.to_json(run_dir / f'eval_{cfg.eval.set}.json')}")
    print(f"\ncheckpoints: {run_dir / 'checkpoints'} (best.pt, last.pt)")
    print(f"logs:        {run_dir / 'logs'}")
    print(f"total time:  {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
