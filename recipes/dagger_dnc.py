"""Train a navigation policy with asynchronous DAgger (paper §V, Algorithm 1).

    python recipes/dagger_dnc.py                          # small default: regularized DNC
    python recipes/dagger_dnc.py model.arch=lstm          # ff | lstm | dnc | dnc_reg
    python recipes/dagger_dnc.py preset=paper             # the paper's settings (long)
    python recipes/dagger_dnc.py +resume=runs/dagger_dnc_reg/checkpoints/last.pt

At the end the best checkpoint is evaluated on the interpolation maps and the paper-style
table (Success %, Class. Acc %, A* Ratio per map type) is printed, with the paths of the
checkpoints and logs.
"""

from __future__ import annotations

import time
from pathlib import Path

import hydra
import torch
import utils  # recipes/utils.py: the builders (the script's folder is on sys.path)
from omegaconf import DictConfig, OmegaConf

from memnav_rl.objectives import DAggerLoss
from memnav_rl.trainers import AsyncDAgger, load_policy


@hydra.main(version_base="1.3", config_path="config", config_name="dagger_dnc")
def main(cfg: DictConfig) -> None:
    t0 = time.perf_counter()
    torch.manual_seed(cfg.env.seed)
    run_dir = Path(cfg.logger.log_dir).absolute() / (cfg.logger.exp_name or f"dagger_{cfg.model.arch}")
    config = OmegaConf.to_container(cfg, resolve=True)

    # Global shared parameters theta: the policy; J, the update counter, lives in the trainer.
    policy = utils.make_policy(cfg.model)
    config["model"] = dict(policy.config)
    # L2 on the memory/LSTM group exists for dnc_reg only; other archs ignore loss.l2_lambda.
    has_l2_group = bool(getattr(policy, "regularized_parameters", list)())
    loss = DAggerLoss(
        policy,
        l2_lambda=cfg.loss.l2_lambda if has_l2_group else None,
        mask_unreachable=cfg.loss.mask_unreachable,
        reduction=cfg.loss.reduction,
    )
    optimizer = utils.make_optimizer(policy, cfg.optim)
    window = cfg.collector.window
    trainer = AsyncDAgger(
        policy,
        utils.make_env(cfg.env.train_maps, cfg.env.envs_per_worker, cfg.env.max_steps),
        num_workers=cfg.collector.num_workers,
        frames_per_batch=cfg.env.envs_per_worker * window,  # B learners x j_max steps
        total_frames=cfg.collector.total_frames,
        mode=cfg.collector.mode,
        loss_module=loss,
        optimizer=optimizer,
        beta=utils.make_beta(cfg.loss.beta),
        max_grad_norm=cfg.optim.max_grad_norm,
        validator=utils.make_validator(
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
        trainer.resume(cfg.resume)
    frames_before = int(trainer.counters["frames"])

    # Algorithm 1, for every learner at once.
    with trainer:  # starts the worker processes; always shuts them down
        for batch in trainer.collect():  # observe q_t, act u_t ~ mu_J, label mu(i_t), j_max steps
            metrics = trainer.update(batch)  # d theta = grad H(mu_J, e_mu); update theta; J += 1
            trainer.push_weights()  # every learner now acts with the new global theta
            trainer.log(metrics)  # scalars, progress bar; validation + checkpoints when due
    trainer.validate()  # final validation; writes last.pt (and best.pt if it is the best)
    train_s = time.perf_counter() - t0

    frames_now = int(trainer.counters["frames"]) - frames_before
    print(f"\ntrained {frames_now:,} frames ({int(trainer.counters['frames']):,} in all, "
          f"{int(trainer.counters['updates']):,} updates) in {train_s:.0f} s "
          f"({frames_now / train_s:.0f} frames/s overall)")
    print(f"validation: {trainer.last_validation}")
    best = run_dir / "checkpoints" / "best.pt"
    if cfg.eval.enabled:
        policy_best, _ = load_policy(best)
        result = utils.make_evaluator(cfg.eval.set)(policy_best, label=cfg.model.arch)
        print(f"\n{cfg.model.arch} on the {cfg.eval.set} maps (best checkpoint):\n")
        print(result.to_markdown())
    print(f"\ncheckpoints: {run_dir / 'checkpoints'} (best.pt, last.pt)")
    print(f"logs:        {run_dir / 'logs'}")
    print(f"total time:  {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
