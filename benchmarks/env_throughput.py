"""Env steps per second of GridNavEnv (random actions, lidar on) beside Farama Minigrid.

Prints a markdown table: for B = 1, 64, 256 the throughput of

- ``loop``: ``env.step_and_maybe_reset`` in a Python loop (a step, ``step_mdp`` and the
  automatic partial reset of the envs that are done), random actions drawn with torch;
- ``rollout``: ``env.rollout(T, break_when_any_done=False)`` (the same plus stacking the
  whole trajectory, random actions from the action spec);

and, in the same run, a single ``MiniGrid-Empty-8x8-v0`` env stepped with random actions
(reset when done). Each figure is the best of ``--repeats`` timings.

    python benchmarks/env_throughput.py            # --threads 2 to compare
    python benchmarks/env_throughput.py --device cuda --batch 65536 --lidar-cache off

``--device`` (default cpu) puts the env there; ``--lidar-cache on|off`` forces the per-cell
observation table or the per-step beam trace (default: the env's own choice).
"""

from __future__ import annotations

import argparse
import time

import torch

from memnav_rl.envs import GridNavEnv


def _loop(env: GridNavEnv, steps: int) -> float:
    gen = torch.Generator(device=env.device).manual_seed(0)
    td = env.reset()
    n = env.batch_size[0]
    start = time.perf_counter()
    for _ in range(steps):
        td["action"] = torch.randint(4, (n,), generator=gen, device=env.device)
        _, td = env.step_and_maybe_reset(td)
    if env.device.type == "cuda":
        torch.cuda.synchronize()
    return n * steps / (time.perf_counter() - start)


def _rollout(env: GridNavEnv, steps: int) -> float:
    env.reset()
    start = time.perf_counter()
    env.rollout(steps, break_when_any_done=False)
    if env.device.type == "cuda":
        torch.cuda.synchronize()
    return env.batch_size[0] * steps / (time.perf_counter() - start)


def _minigrid(steps: int) -> float | None:
    try:
        import gymnasium as gym
        import minigrid  # noqa: F401  (registers the MiniGrid envs)
    except ImportError:
        return None
    env = gym.make("MiniGrid-Empty-8x8-v0")
    env.reset(seed=0)
    env.action_space.seed(0)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--threads", type=int, default=1,
        help="torch intra-op threads (1 is fastest for these small ops, even on 2 cores)",
    )
    parser.add_argument("--device", default="cpu", help="where the env runs (default cpu)")
    parser.add_argument("--lidar-cache", choices=("auto", "on", "off"), default="auto",
                        help="observation table (on), beam trace each step (off), or auto")
    parser.add_argument("--maps", default="train", help="map-set name")
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 64, 256])
    parser.add_argument("--frames", type=int, default=200_000, help="env steps per timing")
    parser.add_argument("--max-iters", type=int, default=4000, help="at most this many steps")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    mg = [_minigrid(20_000) for _ in range(args.repeats)]
    mg_best = max(mg) if mg[0] is not None else None
    rows = []
    for b in args.batch:
        cache = {"auto": None, "on": True, "off": False}[args.lidar_cache]
        env = GridNavEnv(args.maps, batch_size=[b], seed=0, device=args.device, lidar_cache=cache)
        steps = min(args.max_iters, max(200, args.frames // b))
        _loop(env, 50)
        _rollout(env, 50)
        for name, fn in (("loop", _loop), ("rollout", _rollout)):
            best = max(fn(env, steps) for _ in range(args.repeats))
            rows.append((name, b, best))

    print(f"torch threads: {args.threads}, device: {args.device}, maps: {args.maps!r}, "
          f"lidar cache: {args.lidar_cache}\n")
    print("| method | B | env steps/s | x Minigrid |")
    print("|---|---:|---:|---:|")
    for name, b, best in rows:
        ratio = f"{best / mg_best:.1f}" if mg_best else "n/a"
        print(f"| GridNavEnv {name} | {b} | {best:,.0f} | {ratio} |")
    if mg_best:
        print(f"| Minigrid MiniGrid-Empty-8x8-v0 | 1 | {mg_best:,.0f} | 1.0 |")
    else:
        print("| Minigrid (not installed: pip install minigrid) | 1 | n/a | n/a |")


if __name__ == "__main__":
    main()
