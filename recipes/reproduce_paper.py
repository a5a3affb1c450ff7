"""Reproduce the paper's study over seeds: train, evaluate, estimate VC, report.

    python recipes/reproduce_paper.py plan --protocols fast paper       # what would run, and its cost
    python recipes/reproduce_paper.py run --protocols fast              # run (resumes; skips what is done)
    python recipes/reproduce_paper.py run --protocols fast --archs lstm --seeds 0 1 --budget-hours 2
    python recipes/reproduce_paper.py measure                           # measures.csv of every run from its policy.pt
    python recipes/reproduce_paper.py report                            # docs/reproduction.md from results/
    python recipes/reproduce_paper.py zoo                               # weights-only checkpoints, one per arch

The whole study, every run keeping its policy: ``run --protocols fast reg_sweep lstm_reg beyond
reg_norm confirm paper``, then ``measure`` and ``report`` (``--out results``, the default). The
study it replaced lies in ``results/earlier/``, and the report names the verdicts that changed.

Protocols (``recipes/study/protocols.py``): ``fast`` (the front door's small default, 10 seeds),
``paper`` (RMSProp 1e-4, beta = 0 from the first frame, no clipping, 1M frames, 5 seeds),
``reg_norm`` (the L2 normalisations at the paper's lambda = 0.1), ``reg_sweep`` and
``lstm_reg`` (lambda over four decades for the regularized DNC and the LSTM, 3 seeds), ``beyond`` (the
fast protocol for GRU, windowed transformer and LRU, reported apart), and ``confirm`` (the
regularized DNC at the front door's default, which the sweep chose, on 5 fresh seeds).

Each run trains with ``recipes/dagger_dnc.py`` in a subprocess, then evaluates its
``best.pt`` (selected on training maps only) on three draws of the interpolation and
extrapolation sets and estimates its VC dimension, writing under ``results/``. A run that
stopped resumes from its ``last.pt``; a finished run is skipped. ``--jobs`` runs several
side by side (each training uses ``collector.num_workers`` worker processes: on 2 cores
one job at a time is fastest).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

import study

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "dagger_dnc.py"


def _hardware() -> dict:
    import torch

    return {
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "device": "cpu",
    }


def _code_version() -> str:
    try:
        out = subprocess.run(
            ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
            capture_output=True, text=True, check=True, timeout=10,
        )
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _write_status(run_dir: Path, status: dict) -> None:
    tmp = run_dir / "run.json.tmp"
    tmp.write_text(json.dumps(status, indent=1, sort_keys=True))
    os.replace(tmp, run_dir / "run.json")


STALL_S = 900.0  # seconds without a new log line before a training is taken as hung


def _train_command(run: study.Run, run_dir: Path, extra: Sequence[str] = ()) -> list[str]:
    """The dagger_dnc.py command line of one run: its overrides, then where it writes."""
    last = run_dir / "checkpoints" / "last.pt"
    cmd = [
        sys.executable, str(RECIPE), *run.overrides, *extra,
        f"logger.log_dir={study.hydra_value(run_dir.parent)}",
        f"logger.exp_name={study.hydra_value(run_dir.name)}",
        "logger.progress_bar=false",
        "eval.enabled=false",
        f"hydra.run.dir={study.hydra_value(run_dir / 'hydra')}",
        "hydra.output_subdir=null",
    ]
    if last.is_file():
        cmd.append(f"+resume={study.hydra_value(last)}")
    return cmd


def _train(
    run: study.Run, run_dir: Path, status: dict, extra: Sequence[str] = (), stall_s: float = STALL_S
) -> None:
    """Train (or continue training) with dagger_dnc.py; raises on a failed run."""
    cmd = _train_command(run, run_dir, extra)
    start = time.perf_counter()
    with open(run_dir / "train.log", "a") as log:
        log.write(f"\n$ {' '.join(cmd)}\n")
        log.flush()
        # Its own process group, so that a stalled training is stopped with its workers.
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, process_group=0)
        returncode = _wait_or_stop_stalled(proc, run_dir, stall_s)
    status["train_wall_s"] = status.get("train_wall_s", 0.0) + time.perf_counter() - start
    if returncode != 0:
        _write_status(run_dir, {**status, "state": "failed", "returncode": returncode})
        raise RuntimeError(f"{run.key}: training exited with {returncode}; see {run_dir / 'train.log'}")


def _last_progress(run_dir: Path) -> float:
    """The newest modification time among the run's log files (its sign of life)."""
    paths = [run_dir / "train.log", *(run_dir / "logs").rglob("*.csv")]
    return max((p.stat().st_mtime for p in paths if p.is_file()), default=0.0)


def _wait_or_stop_stalled(proc: subprocess.Popen, run_dir: Path, stall_s: float) -> int:
    """Wait for ``proc``; if its logs stop moving for ``stall_s`` seconds (a collector that
    hangs after a worker failed to start, say), stop its process group: SIGTERM first, which
    saves ``last.pt``, then SIGKILL. Returns the exit code (negative: killed)."""
    started = time.time()
    while True:
        try:
            return proc.wait(timeout=min(10.0, stall_s))
        except subprocess.TimeoutExpired:
            pass
        if time.time() - max(_last_progress(run_dir), started) > stall_s:
            for sig, grace in ((signal.SIGTERM, 60), (signal.SIGKILL, 10)):
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, sig)
                try:
                    proc.wait(timeout=grace)
                    break
                except subprocess.TimeoutExpired:
                    continue
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)  # workers the training left behind
            with open(run_dir / "train.log", "a") as log:
                log.write(f"\n[reproduce_paper] no progress for {stall_s:.0f} s: stopped\n")
            return proc.wait() or 1


def _evaluate(
    run: study.Run, run_dir: Path, status: dict, max_maps: int | None = None,
    vc_episodes: int = study.VC_EPISODES,
) -> None:
    """Episodes of best.pt on every draw of both test sets, then the VC estimate."""
    import torch

    from memnav_rl.evaluation import (
        collect_vc_dataset,
        estimate_vc,
        eval_set,
        evaluate,
        write_rows_csv,
    )
    from memnav_rl.evaluation.results import EPISODE_FIELDS
    from memnav_rl.trainers.checkpoint import load_checkpoint, load_policy

    torch.set_num_threads(1)
    best = run_dir / "checkpoints" / "best.pt"
    policy, _ = load_policy(run_dir / study.POLICY_FILE)
    counters = load_checkpoint(run_dir / "checkpoints" / "last.pt")["counters"]
    status["frames"] = int(counters.get("frames", 0))
    status["updates"] = int(counters.get("updates", 0))
    status["best_counters"] = {k: float(v) for k, v in load_checkpoint(best)["counters"].items()
                               if isinstance(v, (int, float))}
    start = time.perf_counter()
    rows = []
    for name in study.TEST_SETS:
        for draw in study.TEST_DRAWS:
            test = eval_set(name, seed=draw)
            maps = list(test.maps)[: max_maps or None]
            result = evaluate(policy, maps, max_steps=test.max_steps)
            extra = {"test_set": name, "draw": draw}
            rows += [{**extra, **{k: e.get(k, "") for k in EPISODE_FIELDS}} for e in result.episodes]
    write_rows_csv(rows, run_dir / "episodes.csv", fieldnames=["test_set", "draw", *EPISODE_FIELDS])
    status["eval_wall_s"] = time.perf_counter() - start

    start = time.perf_counter()
    data = collect_vc_dataset(
        policy, episodes=vc_episodes, map_set="train", seed=0, batch_size=min(50, vc_episodes)
    )
    estimate = estimate_vc(data.features, data.actions, C=1.0)
    write_rows_csv(estimate.rows(model=run.name), run_dir / "vc.csv")
    if run.seed == 0:  # Fig. 4 for one seed per arch: the 2-D projection, by action
        import numpy as np

        feats = data.features.double().numpy()
        centred = feats - feats.mean(axis=0)
        _, sing, vt = np.linalg.svd(centred, full_matrices=False)
        proj = centred @ vt[:2].T
        ratio = (sing[:2] ** 2) / max(float((sing**2).sum()), 1e-300)
        pca_rows = [
            {"pc1": f"{x:.6g}", "pc2": f"{y:.6g}", "action": int(a)}
            for (x, y), a in zip(proj.tolist(), data.actions.tolist())
        ]
        write_rows_csv(pca_rows, run_dir / "pca.csv")
        status["pca_explained"] = [float(r) for r in ratio]
    status["vc_wall_s"] = time.perf_counter() - start


def _keep_policy(run: study.Run, run_dir: Path) -> Path:
    """``policy.pt``: best.pt's weights and config, without the optimizer; written once."""
    import torch

    from memnav_rl.trainers.checkpoint import load_checkpoint, load_policy, save_checkpoint

    target = run_dir / study.POLICY_FILE
    if target.is_file():
        return target  # written once: a committed policy is never rewritten
    best = run_dir / "checkpoints" / "best.pt"
    policy, config = load_policy(best)
    counters = {k: v for k, v in load_checkpoint(best)["counters"].items() if isinstance(v, (int, float))}
    if any(t.dtype != torch.float32 for t in policy.state_dict().values() if t.is_floating_point()):
        raise ValueError(f"{run.key}: best.pt holds weights that are not float32")
    config = {**config, "model": dict(policy.config), "study": {"run": run.key, "overrides": list(run.overrides)}}
    return save_checkpoint(target, policy, None, config, counters)


def _clear_legacy(run_dir: Path) -> None:
    """Empty the folder of a run finished before runs kept their policy (it is redone at
    this code version; the old files stay in the project's history)."""
    for child in run_dir.iterdir():
        if child.is_dir() and not child.is_symlink():
            shutil.rmtree(child)
        else:
            child.unlink()


def _link_alias(run: study.Run, out: Path) -> dict:
    """Point an alias's folder at its canonical run's (a relative symbolic link)."""
    canonical = study.run_by_key(run.alias_of)
    if not study.is_done(canonical, out):
        raise RuntimeError(f"{run.key} is {run.alias_of}, which is not done yet")
    link, target = run.dir(out), canonical.dir(out)
    if link.is_symlink():
        link.unlink()
    elif link.exists():
        shutil.rmtree(link)  # the alias's own training from before runs kept their policy
    link.parent.mkdir(parents=True, exist_ok=True)
    link.symlink_to(os.path.relpath(target, link.parent), target_is_directory=True)
    return study.read_status(run, out)


def run_one(
    run: study.Run, out: Path, extra: Sequence[str] = (), max_maps: int | None = None,
    vc_episodes: int = study.VC_EPISODES,
) -> dict:
    """Train, evaluate and estimate one run, resuming whatever part is not done.

    ``extra`` (Hydra overrides appended to the run's own), ``max_maps`` and ``vc_episodes``
    shrink a run for tests; the study leaves them at their defaults.
    """
    if run.alias_of is not None:
        return _link_alias(run, out)
    run_dir = run.dir(out)
    if run_dir.is_symlink():  # an alias once; now a run of its own
        run_dir.unlink()
    run_dir.mkdir(parents=True, exist_ok=True)
    status = study.read_status(run, out)
    if status.get("state") == "done" and not study.is_done(run, out):
        status = {}  # finished before runs kept their policy: redone at this code version
    if status.get("state") == "done":
        return status
    if not status.get("trained") and not (run_dir / "checkpoints" / "last.pt").is_file():
        _clear_legacy(run_dir)  # nothing to resume from: start clean (no appended logs)
        status = {}
    status.update(
        protocol=run.protocol, name=run.name, arch=run.arch, seed=run.seed,
        overrides=list(run.overrides), variant=run.variant, planned_frames=run.frames,
        hardware=_hardware(), code=_code_version(), state="training",
    )
    _write_status(run_dir, status)
    if not status.get("trained"):
        _train(run, run_dir, status, extra)
        status["trained"] = True
        _write_status(run_dir, {**status, "state": "evaluating"})
    _keep_policy(run, run_dir)
    _evaluate(run, run_dir, status, max_maps, vc_episodes)
    status["state"] = "done"
    status["finished"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    _write_status(run_dir, status)
    return status


def _train_success(policy) -> dict[str, float]:
    """Greedy success (%) on every training map, and on its cul-de-sacs (the baseline a
    user already has: the training set itself)."""
    from memnav_rl.envs import map_set
    from memnav_rl.evaluation import INTERP_MAX_STEPS, evaluate

    episodes = evaluate(policy, map_set("train"), max_steps=INTERP_MAX_STEPS).episodes
    cds = [e for e in episodes if e["kind"] == "cul_de_sac"]
    return {"success": 100.0 * sum(e["success"] for e in episodes) / len(episodes),
            "cds_success": 100.0 * sum(e["success"] for e in cds) / len(cds)}


def measure_run(run_dir: Path, episodes: int = study.VC_EPISODES) -> Path:
    """``measures.csv`` of one run from its ``policy.pt`` alone: every measure of
    :func:`memnav_rl.evaluation.generalization.generalization_measures`, one row each
    (``measure,value``), each value to 10 significant digits: the SVM and ball solvers' last
    bits can depend on the solves before them, so the file is the same on every call (the
    hard-margin η to about 1e-6 relative: its solver is iterated to a tolerance)."""
    import torch

    from memnav_rl.evaluation.generalization import generalization_measures
    from memnav_rl.trainers.checkpoint import load_policy

    torch.set_num_threads(1)
    policy, _ = load_policy(run_dir / study.POLICY_FILE)
    values = generalization_measures(policy, episodes=episodes, seed=0, train_success=_train_success)
    target = run_dir / study.MEASURES_FILE
    tmp = target.with_suffix(".csv.tmp")
    tmp.write_text("measure,value\n" + "".join(f"{k},{float(v):.10g}\n" for k, v in values.items()))
    os.replace(tmp, target)
    return target


def cmd_measure(args: argparse.Namespace) -> int:
    """measures.csv for every done run that has none (``--force``: recompute them all)."""
    from tqdm.auto import tqdm

    seen, todo = set(), []
    for run in study.plan(args.protocols, args.archs, args.seeds):
        if run.alias_of is not None or not study.is_done(run, args.out):
            continue
        run_dir = run.dir(args.out).resolve()
        if run_dir in seen or (not args.force and (run_dir / study.MEASURES_FILE).is_file()):
            continue
        seen.add(run_dir)
        todo.append(run)
    print(f"{len(todo)} runs to measure")
    for run in tqdm(todo, desc="measures", unit="run"):
        start = time.perf_counter()
        measure_run(run.dir(args.out), args.vc_episodes)
        tqdm.write(f"measured {run.key} in {time.perf_counter() - start:.0f} s")
    return 0


def _one_subprocess(run: study.Run, args: argparse.Namespace) -> tuple[study.Run, int]:
    out = args.out
    if run.alias_of is not None:  # nothing to train: a link to its canonical run
        try:
            _link_alias(run, out)
        except RuntimeError as err:
            print(f"error: {err}", file=sys.stderr)
            return run, 1
        return run, 0
    cmd = [sys.executable, __file__, "one", run.protocol, run.name, str(run.seed), "--out", str(out),
           *_shrink_flags(args)]
    log = run.dir(out)
    log.mkdir(parents=True, exist_ok=True)
    with open(log / "driver.log", "a") as fh:
        proc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, check=False)
    return run, proc.returncode


def _shrink_flags(args: argparse.Namespace) -> list[str]:
    flags = [f"--override={o}" for o in args.override]
    if args.max_maps is not None:
        flags.append(f"--max-maps={args.max_maps}")
    if args.vc_episodes != study.VC_EPISODES:
        flags.append(f"--vc-episodes={args.vc_episodes}")
    return flags


def cmd_plan(args: argparse.Namespace) -> list[study.Run]:
    runs = study.plan(args.protocols, args.archs, args.seeds)
    todo = [r for r in runs if not study.is_done(r, args.out)]
    frames = sum(r.frames for r in todo)
    print(f"{len(runs)} runs planned, {len(runs) - len(todo)} done, {len(todo)} to do "
          f"({frames:,} training frames)")
    for protocol in args.protocols:
        mine = [r for r in todo if r.protocol == protocol]
        if mine:
            names = sorted({r.name for r in mine})
            print(f"  {protocol}: {len(mine)} runs ({', '.join(names)}; seeds "
                  f"{sorted({r.seed for r in mine})})")
    return todo


def cmd_run(args: argparse.Namespace) -> int:
    from tqdm.auto import tqdm

    todo = cmd_plan(args)
    if not todo:
        return 0
    deadline = time.monotonic() + args.budget_hours * 3600 if args.budget_hours else None
    total = sum(r.cost() for r in todo)
    failed = []
    bar = tqdm(total=round(total / 1000), unit="kcost", desc="study", smoothing=0.0)
    pending = list(todo)
    attempts: dict[str, int] = defaultdict(int)
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = {}

        def submit_next() -> None:
            if pending and (deadline is None or time.monotonic() < deadline):
                run = pending.pop(0)
                futures[pool.submit(_one_subprocess, run, args)] = run

        for _ in range(args.jobs):
            submit_next()
        while futures:
            done = next(as_completed(futures))
            run, code = done.result()
            del futures[done]
            state = study.read_status(run, args.out)
            if code != 0 and attempts[run.key] < args.retries:
                attempts[run.key] += 1
                tqdm.write(f"retry  {run.key} (exit {code}; attempt {attempts[run.key] + 1}, resumes from last.pt)")
                pending.insert(0, run)
                submit_next()
                continue
            bar.update(round(run.cost() / 1000))
            if code != 0:
                failed.append(run.key)
            tqdm.write(f"{'done  ' if code == 0 else 'FAILED'} {run.key} "
                       f"train {state.get('train_wall_s', 0):.0f} s, eval+vc "
                       f"{state.get('eval_wall_s', 0) + state.get('vc_wall_s', 0):.0f} s")
            submit_next()
    bar.close()
    if pending:
        print(f"budget reached: {len(pending)} runs left; run the same command again to go on")
    if failed:
        print(f"failed: {', '.join(failed)} (see each run's train.log / driver.log)")
        return 1
    return 0


def cmd_one(args: argparse.Namespace) -> int:
    matches = [r for r in study.protocol_runs(args.protocol) if r.name == args.name and r.seed == args.seed]
    if not matches:
        print(f"error: no run {args.protocol}/{args.name}/seed{args.seed} in the study", file=sys.stderr)
        return 2
    run_one(matches[0], args.out, args.override, args.max_maps, args.vc_episodes)
    return 0


def default_earlier(out: Path) -> Path | None:
    """The earlier study a report of ``out`` compares with: ``out/earlier`` where a study
    that replaced another keeps it, else the committed ``results/`` for a study under way
    in ``results/next``, else none."""
    if (Path(out) / "earlier").is_dir():
        return Path(out) / "earlier"
    if Path(out).resolve() == (ROOT / "results" / "next").resolve():
        return ROOT / "results"
    return None


def cmd_report(args: argparse.Namespace) -> int:
    from study.report import write_report

    readme = args.readme
    if readme is None and args.out.resolve() == (ROOT / "results").resolve():
        readme = ROOT / "README.md"  # the committed study updates the README's headline
    earlier = default_earlier(args.out) if args.earlier is None else args.earlier
    path = write_report(args.out, args.doc, readme, earlier=earlier)
    print(f"wrote {path} and the figures under {args.out / 'figures'}")
    return 0


def cmd_zoo(args: argparse.Namespace) -> int:
    from study.zoo import write_zoo

    for path in write_zoo(args.out):
        print(f"wrote {path}")
    return 0


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    def common(p: argparse.ArgumentParser) -> None:
        p.add_argument("--out", type=Path, default=ROOT / "results", help="results folder")

    def shrink(p: argparse.ArgumentParser) -> None:
        p.add_argument("--override", action="append", default=[],
                       help="extra Hydra override for every run (tests: collector.total_frames=400)")
        p.add_argument("--max-maps", type=int, default=None, help="evaluate the first N maps only")
        p.add_argument("--vc-episodes", type=int, default=study.VC_EPISODES)

    for name in ("plan", "run"):
        p = sub.add_parser(name)
        common(p)
        p.add_argument("--protocols", nargs="+", choices=study.PROTOCOLS, default=["fast"])
        p.add_argument("--archs", nargs="+", choices=study.ARCHS + study.BEYOND_ARCHS, default=None)
        p.add_argument("--seeds", nargs="+", type=int, default=None)
        if name == "run":
            p.add_argument("--jobs", type=int, default=1, help="runs side by side")
            p.add_argument("--retries", type=int, default=1,
                           help="times a failed run is tried again (it resumes from its last.pt)")
            p.add_argument("--budget-hours", type=float, default=None,
                           help="start no new run after this many hours (finish the current ones)")
            shrink(p)
    p = sub.add_parser("one", help="one run (used by `run`)")
    common(p)
    p.add_argument("protocol", choices=study.PROTOCOLS)
    p.add_argument("name")
    p.add_argument("seed", type=int)
    shrink(p)
    p = sub.add_parser("measure", help="measures.csv of every done run, from its policy.pt")
    common(p)
    p.add_argument("--protocols", nargs="+", choices=study.PROTOCOLS, default=list(study.PROTOCOLS))
    p.add_argument("--archs", nargs="+", choices=study.ARCHS + study.BEYOND_ARCHS, default=None)
    p.add_argument("--seeds", nargs="+", type=int, default=None)
    p.add_argument("--force", action="store_true", help="recompute runs that have their file")
    p.add_argument("--vc-episodes", type=int, default=study.VC_EPISODES)
    p = sub.add_parser("report")
    common(p)
    p.add_argument("--doc", type=Path, default=ROOT / "docs" / "reproduction.md")
    p.add_argument("--readme", type=Path, default=None,
                   help="README whose headline table is regenerated between its markers "
                        "(default: the project's README when --out is the project's results/)")
    p.add_argument("--earlier", type=Path, default=None,
                   help="results folder of an earlier study: each claims table gives its verdicts "
                        "and names those that changed (default: <out>/earlier where it exists, results/ "
                        "when --out is results/next)")
    p = sub.add_parser("zoo")
    common(p)
    args = parser.parse_args(argv)
    if getattr(args, "jobs", 1) < 1:
        parser.error(f"--jobs must be >= 1, got {args.jobs}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    handler = {"plan": cmd_plan, "run": cmd_run, "one": cmd_one, "measure": cmd_measure,
               "report": cmd_report, "zoo": cmd_zoo}
    result = handler[args.command](args)
    return result if isinstance(result, int) else 0


if __name__ == "__main__":
    sys.exit(main())
