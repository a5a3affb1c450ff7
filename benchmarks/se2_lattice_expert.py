"""Labelled steps per second of SE2NavEnv + SE2LatticeExpert, and its searches per step.

One loop of ``env.step_and_maybe_reset`` on ``TransformedEnv(SE2NavEnv(..., action=
"primitives"), SE2LatticeExpert(threads=...))``: every step is one env step (144-beam lidar,
automatic partial resets) and one label (mapping, the plan check, a search where needed).
Two drivers by default (``--wander``): the expert's own label, and the expert with a random
primitive on 10 % of the steps. The first repeats its episodes exactly (starts facing the
goal), so after each map's first episode its searches are answered from the expert's memo
of earlier searches; the second leaves the plan often and reaches states once, as DAgger's
mixed policy does. For each ``B`` and driver it prints the wall-clock labelled steps/s (in
brackets, per CPU-second of this process), the searches run, the replans (searches at a
step, not a reset) and the searches answered from the memo, per labelled step. The target
is 20,000 labelled steps/s at B = 256 on two cores. ``--threads`` is the expert's threads;
torch's stay at 1 (``--torch-threads``): its idle workers spin on the core the expert's
second thread needs. Each figure is the best of ``--repeats`` timings of ``--steps`` loop
iterations, after a warm-up.

    python benchmarks/se2_lattice_expert.py --threads 2
    python benchmarks/se2_lattice_expert.py --batch 64 256 --wander 0 0.1 0.3 --maps interp
"""

from __future__ import annotations

import argparse
import time

import torch
from torchrl.envs import TransformedEnv

from memnav_rl.envs.se2 import SE2NavEnv
from memnav_rl.experts.se2_lattice import SE2LatticeExpert


def _loop(env: TransformedEnv, td, steps: int, wander: float = 0.0,
          gen: torch.Generator | None = None) -> tuple[float, float, float, float, float, object]:
    """Run ``steps`` iterations from ``td``, driving by the expert's label (a random
    primitive instead on a ``wander`` share of the env steps, drawn from ``gen``); return
    (steps/s, steps/CPU-s, searches/step, replans/step, reused results/step, the last
    tensordict)."""
    n = env.batch_size[0]
    prims = env.base_env.primitives.shape[0]
    t = env.transform
    searches, replans, reused = (int(c.sum()) for c in
                                 (t.num_searches, t.num_replans, t.num_reused_plans))
    start, cpu = time.perf_counter(), time.process_time()
    for _ in range(steps):
        action = td["expert_primitive"]
        if wander > 0:
            other = torch.randint(prims, (n,), generator=gen)
            action = torch.where(torch.rand(n, generator=gen) < wander, other, action)
        td["action"] = action
        _, td = env.step_and_maybe_reset(td)
    wall, used = time.perf_counter() - start, time.process_time() - cpu
    labelled = n * steps
    return (
        labelled / wall,
        labelled / max(used, 1e-12),
        (int(t.num_searches.sum()) - searches) / labelled,
        (int(t.num_replans.sum()) - replans) / labelled,
        (int(t.num_reused_plans.sum()) - reused) / labelled,
        td,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1,
                        help="the expert's threads (SE2LatticeExpert(threads=...))")
    parser.add_argument("--torch-threads", type=int, default=1,
                        help="torch's intra-op threads (the env's lidar)")
    parser.add_argument("--maps", default="train", help="map-set name")
    parser.add_argument("--batch", type=int, nargs="+", default=[256])
    parser.add_argument("--wander", type=float, nargs="+", default=[0.0, 0.1],
                        help="shares of steps driven by a random primitive (0: the expert)")
    parser.add_argument("--steps", type=int, default=300, help="loop iterations per timing")
    parser.add_argument("--warmup", type=int, default=20, help="iterations before timing")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(args.torch_threads)

    print(f"expert threads: {args.threads}, torch threads: {args.torch_threads}, "
          f"maps: {args.maps!r}, steps: {args.steps}\n")
    print("| B | driver | labelled steps/s (per CPU-s) | searches / step | replans / step "
          "| reused search results / step |")
    print("|---|---|---|---|---|---|")
    for b in args.batch:
        for wander in args.wander:
            env = TransformedEnv(
                SE2NavEnv(args.maps, batch_size=[b], seed=0, action="primitives"),
                SE2LatticeExpert(threads=args.threads),
            )
            gen = torch.Generator().manual_seed(0)
            td = env.reset()
            *_, td = _loop(env, td, args.warmup, wander, gen)  # compiles (or loads) numba
            runs = []
            for _ in range(args.repeats):
                *figures, td = _loop(env, td, args.steps, wander, gen)
                runs.append(figures)
            best = max(runs, key=lambda r: r[0])
            searches, replans, reused = (sum(r[i] for r in runs) / len(runs) for i in (2, 3, 4))
            driver = "expert" if wander == 0 else f"expert, {wander:.0%} random"
            print(f"| {b} | {driver} | {best[0]:,.0f} ({best[1]:,.0f}) | {searches:.4f} "
                  f"| {replans:.4f} | {reused:.4f} |")


if __name__ == "__main__":
    main()
