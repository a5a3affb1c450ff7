"""Time to a trained policy: wall seconds from process start to a policy that works.

    python benchmarks/time_to_policy.py                          # ff, lstm, dnc_reg; seeds 0-2
    python benchmarks/time_to_policy.py --arch dnc_reg --seeds 0 1 2 3 4
    python benchmarks/time_to_policy.py --arch dnc_reg -- logger.validate_every=25000

Each run is ``recipes/dagger_dnc.py`` as a user runs it (a fresh process, the recipe's
defaults, then the overrides after ``--``), with ``target.success`` set: training ends at
the first validation whose greedy success on the validation maps' cul-de-sacs
(``target.key=success_cul_de_sac``, the training maps, every 2nd) reaches ``--target``.
The time of a run is the recipe's own ``val/wall_s`` at that validation: seconds since the
recipe's process started (its imports included). The benchmark then scores the checkpoint
the trainer selected at that point (``best.pt``) on the cul-de-sacs of the paper's
interpolation and extrapolation sets; that evaluation is not timed. A run that never
reaches the target within ``collector.total_frames`` is reported as such, with its
checkpoint scored all the same.

The table gives per arch the median and range over seeds of the time, of the frames, and
of both successes; ``--csv`` also writes one row per run.

``--startup`` measures the start-up instead: the recipe run to its first window only
(``collector.total_frames=1``, then the final validation and checkpoints), ``--repeats``
times, and per run the CPU seconds of the learner process and of the workers' side (the
forkserver and the workers it forked), from the kernel's accounts of the processes, with
the recipe's own wall ``total time``. CPU seconds hold on a busy machine too; the wall
figure does not (Linux only: it reaps the orphaned server as a child subreaper)::

    python benchmarks/time_to_policy.py --startup --repeats 3 -- env.envs_per_worker=64

It pauses nothing: run it on an otherwise idle machine (no study, no test suite), since
every figure it prints is a wall time on shared cores.
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from tqdm import tqdm

from memnav_rl.evaluation import eval_set, evaluate
from memnav_rl.trainers import load_policy

ROOT = Path(__file__).resolve().parent.parent
RECIPE = ROOT / "recipes" / "dagger_dnc.py"
KEY = "success_cul_de_sac"


def _scalars(path: Path) -> list[tuple[int, float]]:
    """The (frames, value) rows of one CSV scalar log (none if the file is missing)."""
    if not path.is_file():
        return []
    with path.open() as f:
        return [(int(float(row[0])), float(row[1])) for row in csv.reader(f) if row]


def _cul_de_sac_success(policy, set_name: str) -> float:
    test = eval_set(set_name)
    maps = [m for m in test.maps if m.kind == "cul_de_sac"]
    episodes = evaluate(policy, maps, max_steps=test.max_steps).episodes
    return sum(bool(e["success"]) for e in episodes) / len(episodes)


def run_once(arch: str, seed: int, target: float, overrides: Sequence[str], workdir: Path) -> dict:
    """One recipe run to ``target``; its time, frames and the selected checkpoint's scores."""
    name = f"{arch}_seed{seed}"
    cmd = [
        sys.executable, str(RECIPE), f"model.arch={arch}", f"env.seed={seed}",
        f"target.success={target}", f"target.key={KEY}", "eval.enabled=false",
        "logger.backend=csv", "logger.progress_bar=false", f"logger.log_dir={workdir}",
        f"logger.exp_name={name}", *overrides,
    ]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    process_s = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}:\n{proc.stderr[-3000:]}")
    logs = workdir / name / "logs" / "scalars" / "val"
    success, wall = _scalars(logs / f"{KEY}.csv"), dict(_scalars(logs / "wall_s.csv"))
    reached = next(((f, wall[f]) for f, v in success if v >= target and f in wall), None)
    policy, _ = load_policy(workdir / name / "checkpoints" / "best.pt")
    return {
        "arch": arch,
        "seed": seed,
        "reached": reached is not None,
        "time_s": reached[1] if reached else float("nan"),
        "frames": reached[0] if reached else (success[-1][0] if success else 0),
        "process_s": process_s,
        "interp_cul_de_sac": _cul_de_sac_success(policy, "interp"),
        "extrap_cul_de_sac": _cul_de_sac_success(policy, "extrap"),
    }


def startup_once(arch: str, seed: int, overrides: Sequence[str], workdir: Path) -> dict:
    """One recipe run to its first window; CPU seconds of the learner and of the workers' side."""
    import ctypes
    import resource

    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(36, 1, 0, 0, 0) != 0:  # PR_SET_CHILD_SUBREAPER: the orphaned server comes here
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_CHILD_SUBREAPER) failed")
    cmd = [
        sys.executable, str(RECIPE), f"model.arch={arch}", f"env.seed={seed}", "eval.enabled=false",
        "logger.backend=csv", "logger.progress_bar=false", f"logger.log_dir={workdir}",
        "logger.exp_name=startup", *overrides, "collector.total_frames=1",
    ]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)  # earlier runs' processes included
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    out, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}:\n{err[-3000:]}")
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    learner = usage.ru_utime + usage.ru_stime - before.ru_utime - before.ru_stime
    rest = 0.0
    while True:  # the forkserver (and the workers it reaped), the resource tracker
        try:
            _, _, usage = os.wait4(-1, 0)
        except ChildProcessError:
            break
        rest += usage.ru_utime + usage.ru_stime
    wall = next((float(line.split()[2]) for line in out.splitlines() if line.startswith("total time:")),
                float("nan"))
    return {"arch": arch, "seed": seed, "learner_cpu_s": learner, "workers_cpu_s": rest,
            "total_cpu_s": learner + rest, "wall_s": wall}


def startup_table(rows: Sequence[dict]) -> str:
    """The markdown table of ``--startup``: median [min, max] over the runs."""
    lines = ["| arch | runs | learner CPU (s) | forkserver + workers CPU (s) | total CPU (s) | wall (s) |",
             "|---|---|---|---|---|---|"]
    for arch in dict.fromkeys(r["arch"] for r in rows):
        group = [r for r in rows if r["arch"] == arch]
        cells = [_spread([r[k] for r in group], ".2f")
                 for k in ("learner_cpu_s", "workers_cpu_s", "total_cpu_s", "wall_s")]
        lines.append(f"| {arch} | {len(group)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _spread(values: Sequence[float], fmt: str) -> str:
    values = [v for v in values if v == v]  # NaN: the target was not reached
    if not values:
        return "–"
    return f"{format(statistics.median(values), fmt)} [{format(min(values), fmt)}, {format(max(values), fmt)}]"


def table(rows: Sequence[dict], target: float) -> str:
    """The markdown table: per arch, median [min, max] over seeds."""
    lines = [
        f"| arch | seeds | reached ≥ {target:.0%} | time to target (s) | frames | "
        "interp CdS success (%) | extrap CdS success (%) | process wall (s) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for arch in dict.fromkeys(r["arch"] for r in rows):
        group = [r for r in rows if r["arch"] == arch]
        lines.append(
            f"| {arch} | {' '.join(str(r['seed']) for r in group)} "
            f"| {sum(r['reached'] for r in group)}/{len(group)} "
            f"| {_spread([r['time_s'] for r in group], '.1f')} "
            f"| {_spread([r['frames'] for r in group], ',.0f')} "
            f"| {_spread([100 * r['interp_cul_de_sac'] for r in group], '.1f')} "
            f"| {_spread([100 * r['extrap_cul_de_sac'] for r in group], '.1f')} "
            f"| {_spread([r['process_s'] for r in group], '.1f')} |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    overrides: list[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, overrides = argv[:cut], argv[cut + 1 :]
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--arch", nargs="+", default=["ff", "lstm", "dnc_reg"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--target", type=float, default=0.95)
    parser.add_argument("--csv", type=Path, default=None, help="also write one row per run")
    parser.add_argument("--startup", action="store_true",
                        help="CPU seconds of the start-up: each run stops at its first window")
    parser.add_argument("--repeats", type=int, default=3, help="--startup runs per arch")
    parser.add_argument("--keep", type=Path, default=None,
                        help="keep the runs' folders (logs, checkpoints) here (default: a temp folder)")
    args = parser.parse_args(argv)
    if not 0 < args.target <= 1:
        parser.error(f"--target must be in (0, 1], got {args.target}")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if args.startup:
        with tempfile.TemporaryDirectory(prefix="time_to_policy_") as tmp:
            rows = [startup_once(arch, args.seeds[0], overrides, Path(tmp))
                    for arch in args.arch for _ in range(args.repeats)]
        print(f"\nstart-up to the first window: recipes/dagger_dnc.py {' '.join(overrides) or '(defaults)'}; "
              f"{os.cpu_count()} CPUs; {time.strftime('%Y-%m-%d')}\n")
        print(startup_table(rows))
        return
    rows = []
    with tempfile.TemporaryDirectory(prefix="time_to_policy_") as tmp:
        workdir = Path(tmp) if args.keep is None else args.keep.absolute()
        runs = [(a, s) for a in args.arch for s in args.seeds]
        for arch, seed in tqdm(runs, desc="time to policy", unit="run"):
            rows.append(run_once(arch, seed, args.target, overrides, workdir))
    print(f"\nrecipes/dagger_dnc.py {' '.join(overrides) or '(defaults)'}; {os.cpu_count()} CPUs; "
          f"{time.strftime('%Y-%m-%d')}\n")
    print(table(rows, args.target))
    if args.csv is not None:
        args.csv.parent.mkdir(parents=True, exist_ok=True)
        with args.csv.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        print(f"\nper run: {args.csv}")


if __name__ == "__main__":
    main()
