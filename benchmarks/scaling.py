"""Asynchronous DAgger's frames/s against the number of workers, per backend (markdown table).

    python benchmarks/scaling.py                        # 1 and 2 local, 2 Ray, 2 distributed
    python benchmarks/scaling.py --arch dnc_reg --frames 4000 --repeats 2
    python benchmarks/scaling.py --runs local:1 local:4 ray:4 distributed:4
    python benchmarks/scaling.py --before-timing "CMD" --after-timing "CMD"

A frame is one environment step collected by a worker (policy acts, expert labels) and
used in one learner update (the trainer's whole loop: update, weight push, bookkeeping).
The timer starts after ``--warmup`` updates, so the start of the workers (a Ray instance,
a torch.distributed process group) and first calls are left out. ``--before-timing`` /
``--after-timing`` run a shell command right before / after each timed part (e.g. to pause
other work on a shared machine). The runs are interleaved in each repeat and the best of
``--repeats`` is reported; the last column is each run's share of the local backend's
frames/s at the same number of workers. The Ray rows need ``pip install memnav_rl[ray]``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import torch

from memnav_rl.modules import ARCHS
from memnav_rl.trainers import BACKENDS

sys.path.insert(0, str(Path(__file__).resolve().parent))
import dagger_throughput  # the timed loop, shared with that benchmark

DEFAULT_RUNS = ("local:1", "local:2", "ray:2", "distributed:2")


def _parse_run(text: str) -> tuple[str, int]:
    backend, _, workers = text.partition(":")
    if backend not in BACKENDS or not workers.isdigit() or int(workers) < 1:
        raise argparse.ArgumentTypeError(
            f"a run is BACKEND:WORKERS with BACKEND in {BACKENDS}, got {text!r}"
        )
    return backend, int(workers)


def _hook(command: str | None) -> None:
    if command:
        subprocess.run(command, shell=True, check=False, stdout=subprocess.DEVNULL)


def measure(
    backend: str,
    workers: int,
    *,
    arch: str,
    envs: int,
    window: int,
    frames: int,
    warmup: int,
    before: str | None = None,
    after: str | None = None,
) -> tuple[float, float]:
    """One run: (frames/s, mean policy lag in updates) over its timed part.

    The timed loop is `dagger_throughput.measure`'s (async mode); ``before`` / ``after``
    are shell commands run around the timed part.
    """
    options = {"num_cpus": max(os.cpu_count() or 1, workers)} if backend == "ray" else {}
    fps, _, lag = dagger_throughput.measure(
        arch, workers, envs, window, frames, warmup, "async",
        backend=backend, backend_options=options,
        before=lambda: _hook(before), after=lambda: _hook(after),
    )
    return fps, lag


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", nargs="+", type=_parse_run,
                        default=[_parse_run(r) for r in DEFAULT_RUNS],
                        help="BACKEND:WORKERS, e.g. local:2 ray:2 distributed:2")
    parser.add_argument("--arch", default="lstm", choices=ARCHS)
    parser.add_argument("--envs", type=int, default=16, help="environments per worker (B)")
    parser.add_argument("--window", type=int, default=5, help="j_max: steps per update (T)")
    parser.add_argument("--frames", type=int, default=4000, help="timed frames per run")
    parser.add_argument("--warmup", type=int, default=10, help="updates before the timer")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--before-timing", default=None, help="shell command before each timed part")
    parser.add_argument("--after-timing", default=None, help="shell command after each timed part")
    args = parser.parse_args()

    torch.set_num_threads(1)
    results: dict[tuple[str, int], list[tuple[float, float]]] = {r: [] for r in args.runs}
    for _ in range(args.repeats):
        for backend, workers in args.runs:
            fps, lag = measure(
                backend, workers, arch=args.arch, envs=args.envs, window=args.window,
                frames=args.frames, warmup=args.warmup,
                before=args.before_timing, after=args.after_timing,
            )
            results[(backend, workers)].append((fps, lag))
            print(f"{backend}:{workers}: {fps:.0f} frames/s", flush=True)

    best = {run: max(r) for run, r in results.items()}
    print(
        f"\nAsync DAgger scaling ({args.arch}, {args.envs} envs x window {args.window} per "
        f"worker, {os.cpu_count()} CPU cores, torch {torch.__version__}, 1 torch thread per "
        f"process; best of {args.repeats})\n"
    )
    print("| backend | workers | frames/s | mean policy lag (updates) | × local, same workers |")
    print("|---|---|---|---|---|")
    for (backend, workers), (fps, lag) in best.items():
        local = best.get(("local", workers))
        share = f"{fps / local[0]:.2f}" if local else "–"
        print(f"| {backend} | {workers} | {fps:.0f} | {lag:.2f} | {share} |")


if __name__ == "__main__":
    main()
