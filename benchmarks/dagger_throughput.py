"""Training throughput of asynchronous DAgger: frames/s per architecture (a markdown table).

    python benchmarks/dagger_throughput.py                    # 2 workers, every arch
    python benchmarks/dagger_throughput.py --arch lstm dnc_reg --workers 2 --repeats 3
    python benchmarks/dagger_throughput.py --keep-full-state  # every step's state stored
    python benchmarks/dagger_throughput.py --footprint-only   # bytes per collected frame

With ``--turns N`` the archs' trainers run side by side instead, in N turns each with the
other trainers' workers paused (Linux), and each arch's frames/s and CPU per update are
taken over all its turns: on a machine whose speed drifts, the ratio to the FF's is then
steadier than between runs made one after the other.

    python benchmarks/dagger_throughput.py --arch ff dnc --turns 20 --frames 20000

With ``--repeats`` above 1 it also gives each arch's frames/s over the FF's within each
repeat (the archs of a repeat run back to back, in reverse order every other repeat, so a
steady drift of the machine's speed favours no arch) and their median.

A frame is one environment step that is collected (policy acts, expert labels) *and* used
in one learner update (recomputed logits, cross-entropy, backward, optimizer step, weight
push). The timer starts after the first ``--warmup`` updates, so process start-up and
first-call costs are left out; the best of ``--repeats`` runs is reported (the machine may
be shared). The archs are interleaved in each repeat, so background load hits them alike.

``--cpu`` adds the CPU time per update of the learner process and of all worker processes
together (Linux: from ``/proc``, over the timed part). It is not spent waiting, but on a
shared machine it still drifts with the machine's speed (the FF's moved from 14 to 27 ms
per update in one hour here), so compare archs with ``--turns``, not across runs.

The collected windows keep only each window's start state (``WindowStateCollector``, the
trainer's default); ``--keep-full-state`` stores every step's, as TorchRL's ``Collector``
does. The footprint table gives the bytes per frame of one collected window both ways.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import os
import signal
import statistics
import time
from collections.abc import Callable

import torch
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType
from tqdm import tqdm

from memnav_rl.envs import GridNavEnv, map_set
from memnav_rl.experts import AStarExpert
from memnav_rl.modules import ARCHS, make_policy
from memnav_rl.trainers import AsyncDAgger, WindowStateCollector


def _env(batch_size: int, max_steps: int = 200) -> TransformedEnv:
    return TransformedEnv(
        GridNavEnv(map_set("train"), batch_size=[batch_size], max_steps=max_steps), AStarExpert()
    )


def footprint(arch: str, envs: int, window: int) -> tuple[float, float]:
    """Bytes per frame of one collected ``[envs, window]`` window: (full state, slim)."""
    policy = make_policy(arch)
    sizes = []
    for cls in (Collector, WindowStateCollector):
        env = _env(envs)
        env.append_transform(policy.make_tensordict_primer())
        collector = cls(
            env,
            policy,
            frames_per_batch=envs * window,
            total_frames=envs * window,
            exploration_type=ExplorationType.RANDOM,
        )
        batch = next(iter(collector))
        collector.shutdown()
        sizes.append(
            sum(v.numel() * v.element_size() for v in batch.values(True, True)) / batch.numel()
        )
    return sizes[0], sizes[1]


def _proc_stat(pid: int | str) -> tuple[int, float] | None:
    """(parent pid, CPU seconds user + system so far) of a live process, from ``/proc``;
    None once it has ended."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:  # the process ended meanwhile
        return None
    return int(fields[1]), (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _children_cpu() -> float:
    """CPU seconds (user + system) used so far by this process's live descendants.

    Read from ``/proc`` (Linux); 0.0 where it is missing.
    """
    if not os.path.isdir("/proc"):
        return 0.0
    parents: dict[int, int] = {}
    times: dict[int, float] = {}
    for entry in os.listdir("/proc"):
        stat = _proc_stat(entry) if entry.isdigit() else None
        if stat is not None:
            parents[int(entry)], times[int(entry)] = stat
    mine = {os.getpid()}
    grew = True
    while grew:
        grew = False
        for pid, ppid in parents.items():
            if ppid in mine and pid not in mine:
                mine.add(pid)
                grew = True
    mine.discard(os.getpid())
    return sum(times[p] for p in mine)


def _trainer(
    arch: str,
    workers: int,
    envs: int,
    window: int,
    total_frames: int,
    mode: str,
    keep_full_state: bool = False,
    backend: str = "local",
    backend_options: dict | None = None,
) -> AsyncDAgger:
    """The trainer one run times: ``arch`` from seed 0, the paper's RMSProp."""
    torch.manual_seed(0)
    policy = make_policy(arch)
    return AsyncDAgger(
        policy,
        functools.partial(_env, envs),
        num_workers=workers,
        frames_per_batch=envs * window,
        total_frames=total_frames,
        mode=mode,
        optimizer=torch.optim.RMSprop(policy.parameters(), lr=1e-4),
        progress_bar=False,
        keep_full_state=keep_full_state,
        backend=backend,
        backend_options=backend_options,
    )


def _cpu_of(pids: list[int]) -> float:
    """CPU seconds (user + system) used so far by the live processes ``pids`` (``/proc``)."""
    return sum(stat[1] for stat in map(_proc_stat, pids) if stat is not None)


def measure_in_turns(
    archs: list[str],
    workers: int,
    envs: int,
    window: int,
    frames: int,
    warmup: int,
    turns: int,
    mode: str = "async",
    keep_full_state: bool = False,
) -> dict[str, dict[str, float]]:
    """Every arch's trainer alive side by side, run in turns; per arch: frames/s and the CPU
    ms per update of the learner process and of its workers, over all its turns.

    Each arch gets ``turns`` turns of ``frames / turns`` frames (whole windows), the order
    reversed every other round; the trainers not running have their worker processes
    paused (``SIGSTOP``), so a turn has the machine to itself, and a drift of the
    machine's speed, which moves runs made a minute apart by ±30 % here, falls on every
    arch alike. Linux (``/proc`` and POSIX signals).
    """
    if not os.path.isdir("/proc") or not hasattr(signal, "SIGSTOP"):
        raise RuntimeError("--turns needs Linux (/proc and SIGSTOP / SIGCONT)")
    fpb = envs * window
    per_turn = max(1, round(frames / (turns * fpb)))
    total = fpb * (warmup + per_turn * turns + 2)
    stats = {a: {"frames": 0, "seconds": 0.0, "updates": 0, "learner": 0.0, "workers": 0.0}
             for a in archs}  # fmt: skip
    with contextlib.ExitStack() as stack:
        trainers = {}
        for arch in archs:
            trainers[arch] = stack.enter_context(
                _trainer(arch, workers, envs, window, total, mode, keep_full_state)
            )
        streams = {a: t.collect() for a, t in trainers.items()}
        pids = {a: [p.pid for p in getattr(t.collector, "procs", [])] for a, t in trainers.items()}

        def signal_all(arch: str, sig: int) -> None:
            for pid in pids[arch]:
                os.kill(pid, sig)

        def run(arch: str, updates: int) -> int:
            frames_done = 0
            for _ in range(updates):
                batch = next(streams[arch])
                trainers[arch].update(batch)
                trainers[arch].push_weights()
                frames_done += batch.numel()
            return frames_done

        for arch in archs:
            signal_all(arch, signal.SIGSTOP)
        stack.callback(lambda: [signal_all(a, signal.SIGCONT) for a in archs])
        for arch in archs:
            signal_all(arch, signal.SIGCONT)
            run(arch, warmup)
            signal_all(arch, signal.SIGSTOP)
        for turn in tqdm(range(turns), desc="turns", leave=False):
            for arch in archs if turn % 2 == 0 else archs[::-1]:
                signal_all(arch, signal.SIGCONT)
                t0, cpu0, workers0 = time.perf_counter(), time.process_time(), _cpu_of(pids[arch])
                done = run(arch, per_turn)
                entry = stats[arch]
                entry["seconds"] += time.perf_counter() - t0
                entry["learner"] += time.process_time() - cpu0
                entry["workers"] += _cpu_of(pids[arch]) - workers0
                entry["frames"] += done
                entry["updates"] += per_turn
                signal_all(arch, signal.SIGSTOP)
        for arch in archs:
            signal_all(arch, signal.SIGCONT)
            streams[arch].close()
    return {
        a: {
            "frames_per_s": e["frames"] / e["seconds"],
            "learner_ms": 1e3 * e["learner"] / e["updates"],
            "workers_ms": 1e3 * e["workers"] / e["updates"],
        }
        for a, e in stats.items()
    }


def measure(
    arch: str,
    workers: int,
    envs: int,
    window: int,
    frames: int,
    warmup: int,
    mode: str,
    keep_full_state: bool = False,
    backend: str = "local",
    backend_options: dict | None = None,
    before: Callable[[], None] | None = None,
    after: Callable[[], None] | None = None,
    cpu: dict | None = None,
):
    """One run: (frames/s, updates/s, mean policy lag) over the timed part.

    ``before`` / ``after`` are called right before and after the timed part (``after`` also
    when the run fails in it), e.g. to pause other work on the machine. If ``cpu`` is a
    dict, it receives the CPU milliseconds per timed update of the learner process
    (``"learner_ms"``) and of the worker processes together (``"workers_ms"``).
    """
    fpb = envs * window
    trainer = _trainer(
        arch, workers, envs, window, fpb * warmup + frames, mode, keep_full_state, backend,
        backend_options,
    )  # fmt: skip
    lags: list[float] = []
    t_start = None
    timed_frames = 0
    timed_updates = 0
    try:
        with trainer:
            for batch in trainer.collect():
                metrics = trainer.update(batch)
                trainer.push_weights()
                if trainer.counters["updates"] == warmup:
                    if before is not None:
                        before()
                    t_start = time.perf_counter()
                    cpu_start = (time.process_time(), _children_cpu())
                elif t_start is not None:
                    timed_frames += batch.numel()
                    timed_updates += 1
                    lags.append(metrics.get("policy_lag", 0.0))
            elapsed = time.perf_counter() - t_start
            if cpu is not None:
                learner = time.process_time() - cpu_start[0]
                workers = _children_cpu() - cpu_start[1]
                cpu["learner_ms"] = 1e3 * learner / max(timed_updates, 1)
                cpu["workers_ms"] = 1e3 * workers / max(timed_updates, 1)
    finally:
        if t_start is not None and after is not None:
            after()
    return timed_frames / elapsed, timed_updates / elapsed, sum(lags) / max(len(lags), 1)


def paired_ratios(
    frames_per_s: dict[str, list[float]], base: str = "ff"
) -> dict[str, tuple[list[float], float]]:
    """Each arch's frames/s over ``base``'s in the same repeat, and their median.

    The archs of one repeat run back to back, so a slow or fast spell of the machine moves
    both alike; the ratio of two best-of-N figures may pair a fast ``base`` run with a slow
    one. ``{arch: ([ratio per repeat], median)}`` for every arch but ``base``.
    """
    ref = frames_per_s[base]
    out = {}
    for arch, values in frames_per_s.items():
        if arch == base:
            continue
        ratios = [v / r for v, r in zip(values, ref)]
        out[arch] = (ratios, statistics.median(ratios))
    return out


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
    parser.add_argument(
        "--keep-full-state",
        action="store_true",
        help="store every step's recurrent state (TorchRL's Collector) instead of each window's start",
    )
    parser.add_argument(
        "--turns",
        type=int,
        default=0,
        help="run the archs' trainers side by side in this many turns each, the others' "
        "workers paused (Linux): the ratio a drift of the machine's speed does not move",
    )
    parser.add_argument("--footprint-only", action="store_true", help="only the bytes/frame table")
    parser.add_argument(
        "--cpu",
        action="store_true",
        help="also the CPU ms per update of the learner and of the workers (Linux /proc)",
    )
    args = parser.parse_args()

    torch.set_num_threads(1)
    print("| arch | bytes/frame, every step's state | bytes/frame, window start only |")
    print("|---|---|---|")
    for arch in args.arch:
        full, slim = footprint(arch, args.envs, args.window)
        print(f"| {arch} | {full:,.0f} | {slim:,.0f} |", flush=True)
    if args.footprint_only:
        return
    if args.turns > 0:
        results = measure_in_turns(
            list(args.arch), args.workers, args.envs, args.window, args.frames, args.warmup,
            args.turns, args.mode, args.keep_full_state,
        )  # fmt: skip
        print(
            f"\nAsync DAgger training throughput in turns ({args.mode}, {args.workers} workers x "
            f"{args.envs} envs, window {args.window}, torch {torch.__version__}, 1 torch thread "
            f"per process; {args.turns} turns of about {args.frames // args.turns} frames per "
            "arch, the other archs' workers paused)\n"
        )
        print("| arch | frames/s | × ff | CPU per update: learner (ms) | workers (ms) | in all |")
        print("|---|---|---|---|---|---|")
        base = results.get("ff", {}).get("frames_per_s")
        for arch, r in results.items():
            ratio = f"{r['frames_per_s'] / base:.2f}" if base else "–"
            print(
                f"| {arch} | {r['frames_per_s']:.0f} | {ratio} | {r['learner_ms']:.1f} | "
                f"{r['workers_ms']:.1f} | {r['learner_ms'] + r['workers_ms']:.1f} |"
            )
        return

    runs: dict[str, list[tuple[float, float, float]]] = {arch: [] for arch in args.arch}
    cpus: dict[str, list[dict]] = {arch: [] for arch in args.arch}
    for repeat in range(args.repeats):
        for arch in args.arch if repeat % 2 == 0 else args.arch[::-1]:
            cpu = {} if args.cpu else None
            runs[arch].append(
                measure(
                    arch,
                    args.workers,
                    args.envs,
                    args.window,
                    args.frames,
                    args.warmup,
                    args.mode,
                    args.keep_full_state,
                    cpu=cpu,
                )
            )
            line = f"{arch}: {runs[arch][-1][0]:.0f} frames/s"
            if cpu:
                cpus[arch].append(cpu)
                line += (
                    f", CPU per update: learner {cpu['learner_ms']:.1f} ms, "
                    f"workers {cpu['workers_ms']:.1f} ms"
                )
            print(line, flush=True)
    rows = [(arch, *max(r)) for arch, r in runs.items()]

    storage = "every step's state" if args.keep_full_state else "window-start state only"
    print(
        f"\nAsync DAgger training throughput ({args.mode}, {args.workers} workers x "
        f"{args.envs} envs, window {args.window}, {storage}, torch {torch.__version__}, "
        f"1 torch thread per process; best of {args.repeats})\n"
    )
    print("| arch | frames/s | × ff | updates/s | mean policy lag (updates) |")
    print("|---|---|---|---|---|")
    base = dict((a, f) for a, f, *_ in rows).get("ff")
    for arch, fps, ups, lag in rows:
        ratio = f"{fps / base:.2f}" if base else "–"
        print(f"| {arch} | {fps:.0f} | {ratio} | {ups:.1f} | {lag:.2f} |")
    if base and args.repeats > 1:
        paired = paired_ratios({arch: [r[0] for r in runs[arch]] for arch in runs})
        print("\n× ff within each repeat (the archs run back to back, order reversed every other repeat)\n")
        print("| arch | per repeat | median |")
        print("|---|---|---|")
        for arch, (ratios, median) in paired.items():
            print(f"| {arch} | {', '.join(f'{r:.2f}' for r in ratios)} | {median:.2f} |")
    if args.cpu:
        print("\nCPU time per update, lowest of the repeats (ms; the workers' summed)\n")
        print("| arch | learner process | worker processes | in all |")
        print("|---|---|---|---|")
        for arch, measured in cpus.items():
            learner = min(c["learner_ms"] for c in measured)
            workers = min(c["workers_ms"] for c in measured)
            print(f"| {arch} | {learner:.1f} | {workers:.1f} | {learner + workers:.1f} |")


if __name__ == "__main__":
    main()
