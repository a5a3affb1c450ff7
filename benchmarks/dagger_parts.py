"""Where DAgger's CPU time goes, per part, in CPU seconds per 10 k frames (a markdown table).

    python benchmarks/dagger_parts.py [--arch ff dnc_reg] [--envs 64] [--windows 40]
        [--repeats 3] [--policy PATH ...]

In one process (no workers, no pipes), for each arch at ``--envs`` environments and the
paper's window of 5 steps, the recipe's pieces are timed with ``time.process_time()``:

* collection: one ``[B, 5]`` window of the workers' loop (``WindowStateCollector``: the
  env steps and resets, the A* expert, the acting policy with the expert mixed in at
  beta = 0.5, TorchRL's plumbing);
* the learner's update on one window (the recipe's loss: recurrent-mode forward over the
  window, L2 penalty, backward, gradient clipping, Adam);
* for a DNC, the compiled memory step alone (forward at B; forward and backward), the part
  of the two above that is the memory's arithmetic;
* one greedy validation on the 80 training maps (``env.val_stride=1``), for the arch's
  untrained policy and for each ``--policy`` checkpoint given, and its share per 10 k
  frames at the recipe's ``logger.validate_every`` (50 000 frames).

CPU seconds, not wall time: they can be read on a shared machine, though contention moves
them too, so compare figures of one run only (the archs and repeats are interleaved, and
the median of the repeats is given).
"""

from __future__ import annotations

import argparse
import functools
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
import utils  # the recipe's builders
from omegaconf import OmegaConf

from memnav_rl.modules import _memory_kernel, make_policy
from memnav_rl.modules.memory import DNCMemory
from memnav_rl.trainers import AsyncDAgger, load_policy

_CONFIG = Path(__file__).resolve().parents[1] / "recipes" / "config"
_WINDOW = 5
_VALIDATE_EVERY = 50_000


def _configs(envs: int):
    cfg = OmegaConf.load(_CONFIG / "dagger_dnc.yaml")
    env_cfg = OmegaConf.load(_CONFIG / "env" / "grid.yaml")
    env_cfg.envs_per_worker = envs
    env_cfg.val_stride = 1
    return cfg, env_cfg


def _trainer(arch: str, envs: int, windows: int) -> AsyncDAgger:
    """The recipe's trainer for ``arch`` in one process (``mode="single"``, one worker)."""
    cfg, env_cfg = _configs(envs)
    torch.manual_seed(0)
    policy = utils.make_policy({**cfg.model, "arch": arch})
    loss, group, decay = utils.make_loss(
        policy, cfg.loss, objective="cross_entropy", label_key="expert_action"
    )
    return AsyncDAgger(
        policy,
        utils.make_env(env_cfg),
        num_workers=1,
        frames_per_batch=envs * _WINDOW,
        total_frames=envs * _WINDOW * (windows + 10),
        mode="single",
        loss_module=loss,
        optimizer=utils.make_optimizer(policy, cfg.optim, decay_params=group, weight_decay=decay),
        beta=0.5,
        max_grad_norm=cfg.optim.max_grad_norm,
        progress_bar=False,
    )


def _cpu(fn, calls: int) -> float:
    """CPU seconds per call of ``fn`` (``calls`` calls)."""
    start = time.process_time()
    for _ in range(calls):
        fn()
    return (time.process_time() - start) / calls


def _memory_parts(envs: int) -> dict[str, float]:
    """CPU seconds of one compiled memory step at B = ``envs`` (forward; forward+backward)."""
    memory = DNCMemory()
    g = torch.Generator().manual_seed(0)
    state = {k: torch.rand(envs, *s, generator=g) for k, s in memory.state_shapes().items()}
    state["link"] *= 1.0 / memory.memory_size  # rows and columns sum to at most 1
    xi = torch.randn(envs, memory.interface_size, generator=g)
    grad = torch.randn(envs, memory.num_reads, memory.word_size, generator=g)

    def forward():
        with torch.no_grad():
            _memory_kernel.memory_step(xi, state, memory._epsilon)

    def both():
        x = xi.clone().requires_grad_(True)
        _memory_kernel.memory_step(x, state, memory._epsilon)["read_vectors"].backward(grad)

    forward(), both()
    return {"memory step, forward": _cpu(forward, 20), "memory step, fwd + bwd": _cpu(both, 20)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arch", nargs="+", default=["ff", "dnc_reg"])
    parser.add_argument("--envs", type=int, default=64, help="environments per worker (B)")
    parser.add_argument("--windows", type=int, default=40, help="timed windows per repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--policy", nargs="*", default=[], help="checkpoints to validate too")
    args = parser.parse_args()
    torch.set_num_threads(1)
    frames = args.envs * _WINDOW
    per_10k = 10_000 / frames  # windows per 10 k frames

    trainers, streams, batches = {}, {}, {}
    for arch in args.arch:
        trainers[arch] = _trainer(arch, args.envs, args.repeats * args.windows + 20).start()
        streams[arch] = trainers[arch].collect()
        batches[arch] = [next(streams[arch]) for _ in range(10)]
        for batch in batches[arch][:2]:
            trainers[arch].update(batch.clone())
    _, env_cfg = _configs(args.envs)
    policies = {}
    for arch in args.arch:
        torch.manual_seed(0)  # seed 0's untrained DNC loops until the step limit on most maps
        policies[f"{arch}, untrained"] = make_policy(arch)
    policies.update({path: load_policy(path)[0] for path in args.policy})
    # one validator per policy: its env, built at the first call, carries that policy's primer
    validators = {name: utils.make_validator(env_cfg) for name in policies}
    for name, policy in policies.items():
        validators[name](policy)

    rows: dict[str, list[float]] = {}
    try:
        for _ in range(args.repeats):
            for arch in args.arch:
                stream, trainer, data = streams[arch], trainers[arch], batches[arch]
                collect = _cpu(lambda stream=stream: next(stream), args.windows)
                update = _cpu(
                    lambda t=trainer, d=data: t.update(d[int(t.counters["updates"]) % len(d)].clone()),
                    args.windows,
                )
                rows.setdefault(f"{arch}: collection (env, expert, policy, plumbing)", []).append(
                    collect * per_10k
                )
                rows.setdefault(f"{arch}: learner update (incl. a batch copy)", []).append(
                    update * per_10k
                )
                if arch.startswith("dnc"):
                    parts = _memory_parts(args.envs)
                    # per 10 k frames: the workers' 5 forward steps per window, the
                    # learner's 5 forward and backward steps per update
                    rows.setdefault(f"{arch}: of which memory steps, collection", []).append(
                        parts["memory step, forward"] * _WINDOW * per_10k
                    )
                    rows.setdefault(f"{arch}: of which memory steps, update", []).append(
                        parts["memory step, fwd + bwd"] * _WINDOW * per_10k
                    )
            for name, policy in policies.items():
                seconds = _cpu(functools.partial(validators[name], policy), 1)
                rows.setdefault(f"validation, {name}, CPU s each", []).append(seconds)
    finally:
        for trainer in trainers.values():
            trainer.shutdown()
        for validator in validators.values():
            validator.close()

    print(f"CPU seconds per 10 k frames, B = {args.envs}, window {_WINDOW}, one process, "
          f"torch {torch.__version__}, 1 thread; median of {args.repeats} (interleaved)\n")
    print("| part | CPU s per 10 k frames |")
    print("|---|---|")
    for name, values in rows.items():
        median = statistics.median(values)
        if name.startswith("validation"):  # one validation per validate_every frames
            print(f"| {name}: {median:.3f} | {median * 10_000 / _VALIDATE_EVERY:.3f} |")
        else:
            print(f"| {name} | {median:.3f} |")


if __name__ == "__main__":
    main()
