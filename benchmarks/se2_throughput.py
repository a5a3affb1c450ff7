"""Steps per second of SE2NavEnv (lidar on) and of its SE2Expert labels; the expert's success rates.

Prints a markdown table, for each batch size ``B``:

- ``env``: ``env.step_and_maybe_reset`` in a Python loop with random continuous actions
  (a step with the 144-beam exact lidar, ``step_mdp`` and the automatic partial resets);
- ``env + expert``: the same loop on ``TransformedEnv(env, SE2Expert())`` driven by the
  expert's own label, every step labelled (mapping, planning, pure pursuit, primitive);
- ``expert only``: the labelling alone, ``1 / (1/env+expert − 1/env)`` from the two timings
  (the expert drives in the second loop, so its episodes differ from the random ones).

Each figure is the best of ``--repeats`` timings. With ``--expert-rates`` it also drives the
expert once on every map of the train, interp and extrap sets (both action interfaces)
and prints its success, collision and time-out rates.

    python benchmarks/se2_throughput.py --threads 2
    python benchmarks/se2_throughput.py --expert-rates
"""

from __future__ import annotations

import argparse
import time

import torch
from torchrl.envs import TransformedEnv

from memnav_rl.envs import map_set
from memnav_rl.envs.se2 import SE2NavEnv
from memnav_rl.experts.se2_expert import SE2Expert, SE2ExpertPolicy


def _random_loop(env: SE2NavEnv, steps: int) -> tuple[float, float]:
    gen = torch.Generator().manual_seed(0)
    n = env.batch_size[0]
    scale = torch.tensor([env.v_max, 2 * env.w_max])
    shift = torch.tensor([0.0, env.w_max])
    td = env.reset()
    start, cpu = time.perf_counter(), time.process_time()
    for _ in range(steps):
        td["action"] = torch.rand(n, 2, generator=gen) * scale - shift
        _, td = env.step_and_maybe_reset(td)
    return n * steps / (time.perf_counter() - start), n * steps / (time.process_time() - cpu)


def _expert_loop(env: TransformedEnv, steps: int) -> tuple[float, float]:
    n = env.batch_size[0]
    td = env.reset()
    start, cpu = time.perf_counter(), time.process_time()
    for _ in range(steps):
        td["action"] = td["expert_action"]
        _, td = env.step_and_maybe_reset(td)
    return n * steps / (time.perf_counter() - start), n * steps / (time.process_time() - cpu)


def _rates(name: str, action: str, max_steps: int) -> tuple[float, float, float, int]:
    maps = map_set(name)
    env = TransformedEnv(
        SE2NavEnv(maps, batch_size=[len(maps)], sampling="cycle", seed=0, max_steps=max_steps,
                  action=action),
        SE2Expert(),
    )
    td = env.rollout(max_steps, SE2ExpertPolicy(action), break_when_any_done=False,
                     break_when_all_done=True)
    done = td["next", "done"].squeeze(-1)
    first = done.float().argmax(-1)
    reward = td["next", "reward"].squeeze(-1).gather(1, first[:, None]).squeeze(-1)
    ended = done.any(-1)
    n = len(maps)
    return (
        float(((reward == 1) & ended).sum()) / n,
        float(((reward == -1) & ended).sum()) / n,
        float((~ended).sum()) / n,
        int(first.max()) + 1,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--maps", default="train", help="map-set name of the timing runs")
    parser.add_argument("--batch", type=int, nargs="+", default=[256])
    parser.add_argument("--steps", type=int, default=300, help="loop iterations per timing")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--expert-rates", action="store_true",
                        help="also drive the expert on every train / interp / extrap map")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    print(f"torch threads: {args.threads}, maps: {args.maps!r}\n")
    print("Wall-clock rates, and in brackets per CPU-second of this process (less sensitive")
    print("to other load on the machine; with threads > 1 the CPU figure counts every core).\n")
    print("| B | env steps/s | env + expert steps/s | expert only labels/s |")
    print("|---|---|---|---|")
    for b in args.batch:
        env = SE2NavEnv(args.maps, batch_size=[b], seed=0)
        _random_loop(env, 20)
        t_env = [max(r) for r in zip(*(_random_loop(env, args.steps) for _ in range(args.repeats)))]
        tenv = TransformedEnv(SE2NavEnv(args.maps, batch_size=[b], seed=0), SE2Expert())
        _expert_loop(tenv, 20)
        t_both = [
            max(r) for r in zip(*(_expert_loop(tenv, args.steps) for _ in range(args.repeats)))
        ]
        only = [1.0 / max(1.0 / tb - 1.0 / te, 1e-12) for tb, te in zip(t_both, t_env)]
        cells = [f"{w:,.0f} ({c:,.0f})" for w, c in (t_env, t_both, only)]
        print(f"| {b} | " + " | ".join(cells) + " |")

    if args.expert_rates:
        print("\n| maps | action | success | collision | time-out | longest episode |")
        print("|---|---|---|---|---|---|")
        for name, max_steps in (("train", 400), ("interp", 400), ("extrap", 1500)):
            for action in ("continuous", "primitives"):
                s, c, t, longest = _rates(name, action, max_steps)
                print(f"| {name} | {action} | {s:.1%} | {c:.1%} | {t:.1%} | {longest} |")


if __name__ == "__main__":
    main()
