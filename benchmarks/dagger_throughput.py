"""Training throughput of asynchronous DAgger: frames/s per architecture (a markdown table).

    python benchmarks/dagger_throughput.py                    # 2 workers, every arch
    python benchmarks/dagger_throughput.py --arch lstm dnc_reg --workers 2 --repeats 3

A frame is one environment step that is collected (policy acts, expert labels) *and* used
in one learner update (recomputed logits, cross-entropy, backward, optimizer step, weight
push). The timer starts after the first ``--warmup`` updates, so process start-up and
first-call costs are left out; the best of ``--repeats`` runs is reported (the machine may
be shared).
"""

from __future__ import annotations

import argparse
import functools
import time

import torch
from torchrl.envs import TransformedEnv

from memnav_rl.envs import GridNavEnv, map_set
from memnav_rl.experts import AStarExpert
from memnav_rl.modules import ARCHS, make_policy
from memnav_rl.trainers import AsyncDAgger


def _env(batch_size: int, max_steps: int = 200) -> TransformedEnv:
    return TransformedEnv(
        GridNavEnv(map_set("train"), batch_size=[batch_size], max_steps=max_steps), AStarExpert()
    )


def measure(arch: str, workers: int, envs: int, window: int, frames: int, warmup: int, mode: str):
    """One run: (frames/s, updates/s, mean policy lag) over the timed part."""
    torch.manual_seed(0)
    policy = make_policy(arch)
    fpb = envs * window
    trainer = AsyncDAgger(
        policy,
        functools.partial(_env, envs),
        num_workers=workers,
        frames_per_batch=fpb,
        total_frames=fpb * warmup + frames,
        mode=mode,
        optimizer=torch.optim.RMSprop(policy.parameters(), lr=1e-4),
        progress_bar=False,
    )
    lags: list[float] = []
    t_start = None
    timed_frames = 0
    timed_updates = 0
    with trainer:
        for batch in trainer.collect():
            metrics = trainer.update(batch)
            trainer.push_weights()
            if trainer.counters["updates"] == warmup:
                t_start = time.perf_counter()
            elif t_start is not None:
                timed_frames += batch.numel()
                timed_updates += 1
                lags.append(metrics.get("policy_lag", 0.0))
        elapsed = time.perf_counter() - t_start
    return timed_frames / elapsed, timed_updates / elapsed, sum(lags) / max(len(lags), 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arch", nargs="+", default=list(ARCHS), choices=ARCHS)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--envs", type=int, default=16, help="environments per worker (B)")
    parser.add_argument("--window", type=int, default=5, help="j_max: steps per update (T)")
    parser.add_argument("--frames", type=int, default=12000, help="timed frames per run")
    parser.add_argument("--warmup", type=int, default=10, help="updates before the timer")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--mode", default="async", choices=("async", "sync", "single"))
    args = parser.parse_args()

    rows = []
    for arch in args.arch:
        runs = [
            measure(arch, args.workers, args.envs, args.window, args.frames, args.warmup, args.mode)
            for _ in range(args.repeats)
        ]
        fps, ups, lag = max(runs)
        rows.append((arch, fps, ups, lag))
        print(f"{arch}: {fps:.0f} frames/s", flush=True)

    print(
        f"\nAsync DAgger training throughput ({args.mode}, {args.workers} workers x "
        f"{args.envs} envs, window {args.window}, torch {torch.__version__}, "
        f"1 torch thread per process; best of {args.repeats})\n"
    )
    print("| arch | frames/s | updates/s | mean policy lag (updates) |")
    print("|---|---|---|---|")
    for arch, fps, ups, lag in rows:
        print(f"| {arch} | {fps:.0f} | {ups:.1f} | {lag:.2f} |")


if __name__ == "__main__":
    main()
