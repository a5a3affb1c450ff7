"""Forward + backward time per time step of each policy (the aim: the DNC within 5× the LSTM).

Every arch of ``ARCHS`` by default, the paper's four and those beyond it (GRU, windowed
transformer, LRU); ``--archs`` picks some (the LSTM, the baseline, is always timed).

Training-shaped work: a ``[B, T]`` batch (default B = 64, T = 5, the paper's truncated
BPTT window) under ``set_recurrent_mode(True)``, cross-entropy on the logits, backward.
Also times one sequential step without gradients (what a collector does per env step).
Prints a markdown table; the figure per arch is the best of ``--repeats`` medians.

    python benchmarks/policy_step.py [--batch 64] [--steps 5] [--threads 2] [--repeats 3]
        [--archs lstm gru transformer lru] [--kwargs '{"transformer": {"gated": false}}']
        [--device cuda]

``--device`` runs policies and data there (default cpu); on CUDA every timed call ends
with a synchronisation, so the figures include the kernels' run time.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from tensordict import TensorDict
from torchrl.modules import set_recurrent_mode

from memnav_rl.modules import ARCHS, make_policy


def _batch(policy, batch: int, steps: int, seed: int = 0, device: str = "cpu") -> TensorDict:
    """A ``[batch, steps]`` tensordict with observations, resets and a zero start state."""
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        {
            "observation": torch.randn(batch, steps, 145, generator=g),
            "is_init": torch.zeros(batch, steps, 1, dtype=torch.bool),
        },
        [batch, steps],
    )
    td["is_init"][:, 0] = True
    primer = policy.make_tensordict_primer()
    for key, spec in primer.primers.items(True, True):
        td.set(key, torch.zeros(batch, steps, *spec.shape, dtype=spec.dtype))
    return td.to(device)


def _time(fn, iters: int, device: torch.device) -> tuple[float, float]:
    """Median wall-clock and median process CPU time of ``fn``, in seconds."""
    wall, cpu = [], []
    for _ in range(iters):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        wall.append(time.perf_counter() - w0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--iters", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--archs", nargs="+", choices=ARCHS, default=list(ARCHS))
    parser.add_argument(
        "--kwargs", type=json.loads, default={},
        help='JSON {arch: make_policy kwargs}, e.g. \'{"transformer": {"context": 64}}\'',
    )
    parser.add_argument("--device", default="cpu", help="where policies and data live")
    args = parser.parse_args()
    device = torch.device(args.device)
    if not isinstance(args.kwargs, dict) or set(args.kwargs) - set(ARCHS):
        parser.error(f"--kwargs must map arch names from {ARCHS} to kwargs, got {args.kwargs!r}")
    archs = [a for a in ARCHS if a in args.archs or a == "lstm"]
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    cases = {}
    for arch in archs:
        policy = make_policy(arch, **args.kwargs.get(arch, {})).to(device)
        data = _batch(policy, args.batch, args.steps, device=args.device)
        labels = torch.randint(0, 4, (args.batch, args.steps)).to(device)
        step = data[:, 0].clone()

        def train_step(policy=policy, data=data, labels=labels):
            with set_recurrent_mode(True):
                out = policy(data.clone(False))
            logits = out["logits"].flatten(0, 1)
            loss = torch.nn.functional.cross_entropy(logits, labels.flatten()) + policy.penalty()
            policy.zero_grad(set_to_none=True)
            loss.backward()

        def collect_step(policy=policy, step=step):
            with torch.no_grad():
                policy(step.clone(False))

        train_step()
        collect_step()
        cases[arch] = (train_step, collect_step)

    # Interleave the archs in every repeat so that background load hits them alike;
    # keep the best repeat of each.
    best = {arch: [float("inf")] * 4 for arch in archs}
    for _ in range(args.repeats):
        for arch, (train_step, collect_step) in cases.items():
            figures = (*_time(train_step, args.iters, device),
                       *_time(collect_step, args.iters, device))
            best[arch] = [min(a, b) for a, b in zip(best[arch], figures)]

    per_step = {a: (v[0] / args.steps, v[1] / args.steps, v[2]) for a, v in best.items()}
    base_wall, base_cpu = per_step["lstm"][:2]
    print(
        "| arch | fwd+bwd per step, wall ms | CPU ms | × LSTM (wall / CPU) "
        "| collection step, wall ms |"
    )
    print("|---|---|---|---|---|")
    for arch, (wall, cpu, collect) in per_step.items():
        print(
            f"| {arch} | {1e3 * wall:.2f} | {1e3 * cpu:.2f} "
            f"| {wall / base_wall:.2f} / {cpu / base_cpu:.2f} | {1e3 * collect:.2f} |"
        )
    print(
        f"\nB={args.batch}, T={args.steps}, recurrent mode for fwd+bwd (figures per time step);"
        f" collection = one sequential step of the whole batch without gradients;"
        f" {args.threads} thread(s), device {args.device}, torch {torch.__version__};"
        f" best of {args.repeats} medians"
        f" of {args.iters} calls." + (f" kwargs: {json.dumps(args.kwargs)}." if args.kwargs else "")
    )


if __name__ == "__main__":
    main()
