"""Wall-clock of evaluating one DNC policy on both test sets (paper §VII; the aim: ≤ 30 s).

Runs an untrained ``make_policy("dnc")`` (the network's cost does not depend on training)
on the interpolation set (100 maps, 200 steps) and the extrapolation set (202 maps,
500 steps) with ``evaluate``; prints a markdown table. The first pass also measures the
expert's own path on every map (cached per map afterwards), the second pass reuses it.

    python benchmarks/eval_speed.py [--threads 1] [--repeats 2]

One torch thread is the default: the per-step tensors are small (batch <= 202), so
intra-op threads gain little, and on a busy 2-core machine a second spinning thread can
slow each step down many times over.
"""

from __future__ import annotations

import argparse
import time

import torch

from memnav_rl.evaluation.eval_sets import extrapolation_set, interpolation_set
from memnav_rl.evaluation.metrics import evaluate
from memnav_rl.modules import make_policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--arch", default="dnc")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    policy = make_policy(args.arch)
    sets = [interpolation_set(), extrapolation_set()]
    rows = []
    for rep in range(args.repeats):
        times = {}
        steps = 0
        for ts in sets:
            t0 = time.perf_counter()
            result = evaluate(policy, ts.maps, ts.max_steps)
            times[ts.name] = time.perf_counter() - t0
            steps += sum(e["steps"] for e in result.episodes)
        rows.append((rep, times["interp"], times["extrap"], sum(times.values()), steps))
    print(f"| pass ({args.arch}, {args.threads} threads) | interp (100 maps) s "
          "| extrap (202 maps) s | both (302 episodes) s | policy steps |")
    print("|---|---|---|---|---|")
    for rep, ti, te, tt, n in rows:
        note = "expert paths measured" if rep == 0 else "expert paths cached"
        print(f"| {rep + 1} ({note}) | {ti:.1f} | {te:.1f} | {tt:.1f} | {n} |")


if __name__ == "__main__":
    main()
