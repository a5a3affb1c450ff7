"""Labelled env steps per second: GridNavEnv + AStarExpert under a learner-like driver.

The driver takes a uniformly random action with probability 0.3, else the expert's label
(as DAgger's learner does early on), and resets finished envs with
``step_and_maybe_reset``. A labelled step is one env of the batch advancing one step with
its lidar scan mapped and its label written; the figure covers env, lidar, mapping and
labels together. The same run measures the bare env under the same driver, and a naive
expert that maps with the same occupancy update but runs the pure-Python reference
:func:`~memnav_rl.experts.astar.astar` for every env at every step (on a smaller batch,
scaled to steps/s).

``--planner numba torch`` times both planners of the expert in one run (rows side by
side); ``--device cuda`` runs the env, the lidar, the torch planner and the driver on
that device (the multi-process and naive rows are CPU-only and skipped there).

Usage: ``python benchmarks/expert_throughput.py [--batch 256] [--steps 300] [--processes 2]
[--planner numba torch] [--device cpu]``
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time

import numpy as np
import torch
from torchrl.envs import TransformedEnv

from memnav_rl.envs import GridNavEnv
from memnav_rl.experts import AStarExpert, astar, path_actions, update_occupancy
from memnav_rl.experts.occupancy import OCCUPIED


def _driver(td, gen, label_key):
    n = td.batch_size[0]
    noise = torch.rand(n, generator=gen, device=gen.device) < 0.3
    rand = torch.randint(0, 4, (n,), generator=gen, device=gen.device)
    td["action"] = torch.where(noise, rand, td[label_key]) if label_key else rand
    return td


def _time_env(env, steps, label_key, seed=0, warmup=10):
    """``(wall-clock, process-CPU-time)`` labelled steps/s of ``steps`` batched steps."""
    gen = torch.Generator(device=env.device).manual_seed(seed)
    td = env.reset()
    for _ in range(warmup):
        _, td = env.step_and_maybe_reset(_driver(td, gen, label_key))
    _sync(env.device)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        _, td = env.step_and_maybe_reset(_driver(td, gen, label_key))
    _sync(env.device)
    n = steps * env.batch_size[0]
    return n / (time.perf_counter() - t0), n / (time.process_time() - c0)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _best(runs):
    return max(r[0] for r in runs), max(r[1] for r in runs)


class _NaiveExpert:
    """Same mapping, but a full reference A* for every env at every step."""

    def __init__(self, env: GridNavEnv):
        self.env = env
        n = env.batch_size[0]
        self.occ = np.zeros((n, *env.canvas_shape), dtype=np.uint8)
        self.shapes = np.array([m.shape for m in env.maps])

    def label(self, td, reset):
        n = td.batch_size[0]
        self.occ[reset] = 0
        extent = np.zeros((n, 4), dtype=np.int64)
        extent[:, 2:] = self.shapes[self.env.map_index.numpy()]
        update_occupancy(self.occ, td["lidar"], td["position"], extent)
        pos, goal = td["position"].tolist(), td["goal"].tolist()
        out = torch.zeros(n, dtype=torch.int64)
        for b in range(n):
            h, w = extent[b, 2:]
            path = astar(self.occ[b, :h, :w] == OCCUPIED, pos[b], goal[b])
            if path is not None and len(path) > 1:
                out[b] = path_actions(path[:2])[0]
        td["expert_action"] = out
        return td


def _time_naive(maps, batch, steps, seed=0):
    env = GridNavEnv(maps, batch_size=[batch], seed=seed)
    expert = _NaiveExpert(env)
    gen = torch.Generator().manual_seed(seed)
    td = expert.label(env.reset(), np.ones(batch, dtype=bool))
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        td = env.step(_driver(td, gen, "expert_action"))
        nxt = td["next"]
        done = nxt["done"].squeeze(-1)
        td = nxt.exclude("reward", "done", "terminated", "truncated")
        if done.any():
            td = env.reset(td.set("_reset", done.unsqueeze(-1)))
        td = expert.label(td, done.numpy())
    n = steps * batch
    return n / (time.perf_counter() - t0), n / (time.process_time() - c0)


def _expert_rate(
    maps: str, batch: int, steps: int, repeats: int, seed: int = 0, device: str = "cpu",
    planner: str = "numba",
):
    """Best ``(wall, cpu)`` labelled steps/s of one env + expert, and BFS per labelled step."""
    torch.set_num_threads(1)
    env = TransformedEnv(GridNavEnv(maps, batch_size=[batch], seed=seed, device=device),
                         AStarExpert(planner=planner))
    best = _best([_time_env(env, steps, "expert_action", seed=seed) for _ in range(repeats)])
    labelled = (steps + 10) * repeats * batch
    return best, float(env.transform.planner.num_searches.sum()) / labelled


def _worker(args):
    return _expert_rate(*args)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--maps", default="train", help="map set (default: train)")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=3, help="report the best of this many")
    parser.add_argument("--processes", type=int, default=2,
                        help="worker processes sharing the batch in the multi-process row")
    parser.add_argument("--naive-batch", type=int, default=256)
    parser.add_argument("--naive-steps", type=int, default=10)
    parser.add_argument("--device", default="cpu", help="env, lidar and expert device")
    parser.add_argument("--planner", nargs="+", choices=("numba", "torch"), default=["numba"],
                        help="the expert's planner(s) to time, one row each")
    args = parser.parse_args()
    on_cpu = torch.device(args.device).type == "cpu"
    # One torch thread per process: at these tensor sizes intra-op threads only add overhead;
    # the second core is used by a second process, as a multi-process collector does.
    torch.set_num_threads(1)
    rows = []

    base = GridNavEnv(args.maps, batch_size=[args.batch], seed=0, device=args.device)
    best = _best([_time_env(base, args.steps, None) for _ in range(args.repeats)])
    rows.append(("GridNavEnv alone (random driver, no labels), 1 process", args.batch, best))

    search_rates = {}
    for planner in args.planner:
        best, search_rates[planner] = _expert_rate(
            args.maps, args.batch, args.steps, args.repeats, device=args.device, planner=planner
        )
        rows.append((f"GridNavEnv + AStarExpert({planner} planner), 1 process", args.batch, best))
    expert_row = rows[1]

    if args.processes > 1 and on_cpu and "numba" in args.planner:
        share = args.batch // args.processes
        ctx = mp.get_context("spawn")
        with ctx.Pool(args.processes) as pool:
            out = pool.map(_worker, [(args.maps, share, args.steps, args.repeats, i)
                                     for i in range(args.processes)])
        total = (sum(o[0][0] for o in out), sum(o[0][1] for o in out))
        rows.append((f"GridNavEnv + AStarExpert(numba planner), {args.processes} processes "
                     f"x B={share}",
                     share * args.processes, total))

    naive = None
    if on_cpu:
        naive = _best([_time_naive(args.maps, args.naive_batch, args.naive_steps)
                       for _ in range(2)])
        rows.append(("GridNavEnv + naive expert (reference A* every step), 1 process",
                     args.naive_batch, naive))

    print(f"maps={args.maps!r}, device={args.device}, driver: 30% random actions else the "
          f"label, one torch thread per process, best of {args.repeats}\n")
    print("| setting | B | steps/s (wall clock) | steps/s (process CPU time) |")
    print("|---|---:|---:|---:|")
    for name, batch, (wall, cpu) in rows:
        print(f"| {name} | {batch} | {wall:,.0f} | {cpu:,.0f} |")
    for planner, rate in search_rates.items():
        print(f"\nBFS searches per labelled step (lazy replanning, {planner}): {rate:.3f}")
    if naive is not None:
        print(f"speed-up over the naive expert, 1 process, {args.planner[0]} planner: "
              f"{expert_row[2][0] / naive[0]:,.0f}x (wall), "
              f"{expert_row[2][1] / naive[1]:,.0f}x (CPU time)")
    print("CPU-time figures divide by the CPU seconds each process used, so they are robust "
          "to other load on the machine; the multi-process row sums its workers.")


if __name__ == "__main__":
    main()
