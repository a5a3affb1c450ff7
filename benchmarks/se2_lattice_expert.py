"""Labelled steps per second of SE2NavEnv + SE2LatticeExpert, and its searches per step.

One loop of ``env.step_and_maybe_reset`` on ``TransformedEnv(SE2NavEnv(..., action=
"primitives"), SE2LatticeExpert())`` driven by the expert's own label: every step is one
env step (144-beam lidar, automatic partial resets) and one label (mapping, the plan check,
a search where needed). It prints, for each ``B``, the wall-clock labelled steps/s (and, in
brackets, per CPU-second of this process), the searches per labelled step (each episode's
first plan included) and the replans per labelled step (searches at a step, not a reset).
The target is 20,000 labelled steps/s at B = 256 on two cores. Each figure is the best of
``--repeats`` timings of ``--steps`` loop iterations, after a warm-up.

    python benchmarks/se2_lattice_expert.py --threads 2
    python benchmarks/se2_lattice_expert.py --batch 256 --steps 300 --maps interp
"""

from __future__ import annotations

import argparse
import time

import torch
from torchrl.envs import TransformedEnv

from memnav_rl.envs.se2 import SE2NavEnv
from memnav_rl.experts.se2_lattice import SE2LatticeExpert


def _loop(env: TransformedEnv, td, steps: int) -> tuple[float, float, float, float, object]:
    """Run ``steps`` iterations from ``td``; return (steps/s, steps/CPU-s, searches/step,
    replans/step, the last tensordict)."""
    n = env.batch_size[0]
    searches = int(env.transform.num_searches.sum())
    replans = int(env.transform.num_replans.sum())
    start, cpu = time.perf_counter(), time.process_time()
    for _ in range(steps):
        td["action"] = td["expert_primitive"]
        _, td = env.step_and_maybe_reset(td)
    wall, used = time.perf_counter() - start, time.process_time() - cpu
    labelled = n * steps
    return (
        labelled / wall,
        labelled / max(used, 1e-12),
        (int(env.transform.num_searches.sum()) - searches) / labelled,
        (int(env.transform.num_replans.sum()) - replans) / labelled,
        td,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--maps", default="train", help="map-set name")
    parser.add_argument("--batch", type=int, nargs="+", default=[256])
    parser.add_argument("--steps", type=int, default=300, help="loop iterations per timing")
    parser.add_argument("--warmup", type=int, default=20, help="iterations before timing")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    print(f"torch threads: {args.threads}, maps: {args.maps!r}, steps: {args.steps}\n")
    print("| B | labelled steps/s (per CPU-s) | searches / step | replans / step |")
    print("|---|---|---|---|")
    for b in args.batch:
        env = TransformedEnv(
            SE2NavEnv(args.maps, batch_size=[b], seed=0, action="primitives"),
            SE2LatticeExpert(),
        )
        td = env.reset()
        *_, td = _loop(env, td, args.warmup)  # compiles (or loads) the numba kernels
        runs = []
        for _ in range(args.repeats):
            *figures, td = _loop(env, td, args.steps)
            runs.append(figures)
        best = max(runs, key=lambda r: r[0])
        searches = sum(r[2] for r in runs) / len(runs)
        replans = sum(r[3] for r in runs) / len(runs)
        print(f"| {b} | {best[0]:,.0f} ({best[1]:,.0f}) | {searches:.4f} | {replans:.4f} |")


if __name__ == "__main__":
    main()
