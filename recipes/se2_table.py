"""The SE(2) table of docs/se2.md: short ``env=se2`` DAgger runs of FF, LSTM and DNC on
cul-de-sacs, each evaluated on the interpolation set's cul-de-sacs (does memory help the
velocity-actuated robot as it helps the grid robot?).

    python recipes/se2_table.py                          # 3 archs x 3 seeds, then the table
    python recipes/se2_table.py --seeds 0 --archs ff lstm
    python recipes/se2_table.py --report-only            # the table from the runs on disk
    python recipes/se2_table.py --docs docs/se2.md       # also rewrite the table in the page

Each run is ``recipes/dagger_dnc.py env=se2`` with the overrides printed before it starts
(:func:`run_overrides`), under ``--out/<arch>_seed<seed>``; its final evaluation writes
``eval_interp.json`` there (:class:`~memnav_rl.evaluation.SE2EvalResult`). A run whose
JSON exists is not repeated. The table gives, per arch, the mean over seeds and each
seed's figure: success, collision and time-out rates, the path-length ratio against the
expert's own path and the time to goal (over successful episodes), and the agreement
with the expert on the policy's own trajectories. The page's table lies between the
markers ``<!-- se2-table:start -->`` and ``<!-- se2-table:end -->`` (``--marker`` names
others, for a second table).
"""

from __future__ import annotations

import argparse
import math
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RECIPE = REPO / "recipes" / "dagger_dnc.py"
sys.path.insert(0, str(REPO))

sys.path.insert(0, str(REPO / "recipes"))
import study  # noqa: E402  (hydra_value)

from memnav_rl.evaluation import SE2EvalResult  # noqa: E402

ARCHS = ("ff", "lstm", "dnc")
START, END = "<!-- se2-table:start -->", "<!-- se2-table:end -->"


def markers(name: str = "se2-table") -> tuple[str, str]:
    """The page markers a table named ``name`` lies between."""
    return f"<!-- {name}:start -->", f"<!-- {name}:end -->"


def run_overrides(arch: str, seed: int, frames: int, action: str, out: Path,
                  train_kind: str = "cul_de_sac") -> list[str]:
    """The recipe's overrides of one run: SE(2) training maps of ``train_kind``
    (``"cul_de_sac"`` or ``"both"``), a short budget, beta 1 -> 0 over the first half,
    validation on every 4th training map, evaluation on the interp cul-de-sacs."""
    return [
        "env=se2",
        f"env.action={action}",
        f"env.train_kind={'null' if train_kind == 'both' else train_kind}",
        "env.eval_kind=cul_de_sac",
        "env.envs_per_worker=8",
        "env.val_stride=4",
        f"env.seed={seed}",
        f"model.arch={arch}",
        f"collector.total_frames={frames}",
        f"loss.beta.frames={frames // 2}",
        "optim.lr=2e-3",
        f"logger.validate_every={frames // 2}",
        "logger.progress_bar=false",
        f"logger.log_dir={study.hydra_value(out)}",
        f"logger.exp_name={arch}_seed{seed}",
        "eval.set=interp",
        f"hydra.run.dir={study.hydra_value(out / f'{arch}_seed{seed}' / 'hydra')}",
    ]


def _run(arch: str, seed: int, frames: int, action: str, out: Path, train_kind: str) -> None:
    cmd = [sys.executable, str(RECIPE), *run_overrides(arch, seed, frames, action, out, train_kind)]
    print(f"$ {shlex.join(cmd)}", flush=True)
    t0 = time.perf_counter()
    log = out / f"{arch}_seed{seed}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("w") as handle:
        done = subprocess.run(cmd, stdout=handle, stderr=subprocess.STDOUT, check=False,
                              env={**os.environ, "PYTHONWARNINGS": "ignore"})
    if done.returncode != 0:
        raise SystemExit(f"se2_table.py: the {arch} seed {seed} run failed (exit "
                         f"{done.returncode}); see {log}")
    print(f"  done in {time.perf_counter() - t0:.0f} s", flush=True)


SAMPLED = "eval_interp_sampled{draw}.json"


def sampled_eval(run_dir: Path, draws: int) -> list[Path]:
    """Evaluate a finished run's ``best.pt`` ``draws`` times with sampled actions
    (sample seeds ``0 .. draws-1``) on the maps of its greedy evaluation; each draw is
    written to ``run_dir/eval_interp_sampled<k>.json``, and one already there is kept."""
    import se2_utils
    import yaml

    from memnav_rl.trainers import load_policy

    paths = [run_dir / SAMPLED.format(draw=k) for k in range(draws)]
    if all(p.is_file() for p in paths):
        return paths
    cfg = yaml.safe_load((run_dir / "hydra" / ".hydra" / "config.yaml").read_text())
    policy, _ = load_policy(run_dir / "checkpoints" / "best.pt")
    evaluate = se2_utils.make_evaluator(cfg["env"], cfg["eval"]["set"])  # env.eval_kind's maps
    for k, path in enumerate(paths):
        if not path.is_file():
            evaluate(policy, label=cfg["model"]["arch"], exploration="sampled", sample_seed=k).to_json(path)
    return paths


def _fmt(values: list[float], scale: float, digits: int) -> str:
    vals = [v for v in values if not math.isnan(v)]
    if not vals:
        return "–"
    mean = sum(vals) / len(vals)
    each = ", ".join("–" if math.isnan(v) else f"{scale * v:.{digits}f}" for v in values)
    return f"{scale * mean:.{digits}f} ({each})" if len(values) > 1 else f"{scale * mean:.{digits}f}"


def _sampled_success(run_dir: Path) -> float:
    """Mean success over the sampled draws found in ``run_dir`` (NaN without any)."""
    found = sorted(run_dir.glob(SAMPLED.format(draw="*")))
    rates = [SE2EvalResult.from_json(p).summary()["success"] for p in found]
    return sum(rates) / len(rates) if rates else math.nan


def _mean_success(out: Path, arch: str, seeds: list[int], sampled: bool) -> float:
    rates = []
    for s in seeds:
        run_dir = out / f"{arch}_seed{s}"
        if (run_dir / "eval_interp.json").is_file():
            rates.append(_sampled_success(run_dir) if sampled
                         else SE2EvalResult.from_json(run_dir / "eval_interp.json").summary()["success"])
    rates = [r for r in rates if not math.isnan(r)]
    return sum(rates) / len(rates) if rates else math.nan


def _versus_ff(out: Path, archs: list[str], seeds: list[int], draws: int) -> str:
    """Whether each memory arch's mean success over seeds is above the FF's (greedy, and
    sampled with ``draws``): the question the table answers."""
    if "ff" not in archs:
        return ""
    parts = []
    for mode in ("greedy", "sampled") if draws else ("greedy",):
        ff = _mean_success(out, "ff", seeds, mode == "sampled")
        if math.isnan(ff):
            return ""
        found = []
        for arch in (a for a in archs if a != "ff"):
            mean = _mean_success(out, arch, seeds, mode == "sampled")
            if not math.isnan(mean):
                found.append(f"{arch.upper()} {100 * mean:.1f} % ({'above' if mean > ff else 'not above'} the FF)")
        if found:
            parts.append(f"{mode}: FF {100 * ff:.1f} %, " + ", ".join(found))
    return ("Mean success over seeds, " + "; ".join(parts) + ".") if parts else ""


def table(out: Path, archs: list[str], seeds: list[int], frames: int, action: str,
          train_kind: str = "cul_de_sac", draws: int = 0) -> str:
    """The Markdown table of the runs found under ``out``; with ``draws``, a column of the
    success with sampled actions (mean over that many draws per run)."""
    head = ("| Arch | Seeds | Success % | Collision % | Time-out % | Path ratio | "
            "Time to goal (s) | Agreement % |")
    rule = "|---|---|---|---|---|---|---|---|"
    if draws:
        head, rule = head + f" Success %, sampled ({draws} draws) |", rule + "---|"
    lines = [head, rule]
    n = 0
    for arch in archs:
        found = [(s, out / f"{arch}_seed{s}" / "eval_interp.json") for s in seeds]
        results = [(s, SE2EvalResult.from_json(p)) for s, p in found if p.is_file()]
        if not results:
            continue
        n = len(results[0][1])
        rows = [r.summary() for _, r in results]

        def col(key: str, rows: list[dict] = rows) -> list[float]:
            return [row[key] for row in rows]

        lines.append(
            f"| {arch.upper()} | "
            f"{', '.join(str(s) for s, _ in results)} | "
            f"{_fmt(col('success'), 100, 1)} | {_fmt(col('collision'), 100, 1)} | "
            f"{_fmt(col('truncated'), 100, 1)} | {_fmt(col('path_ratio'), 1, 2)} | "
            f"{_fmt(col('time_to_goal'), 1, 1)} | {_fmt(col('agreement'), 100, 1)} |"
            + (f" {_fmt([_sampled_success(out / f'{arch}_seed{s}') for s, _ in results], 100, 1)} |"
               if draws else "")
        )
    verdict = _versus_ff(out, archs, seeds, draws)
    note = (
        (f"\n\n{verdict}" if verdict else "")
        + f"\n\n{n} interp cul-de-sacs per run, greedy{' (and sampled: each action drawn from the policy, sample seeds 0..' + str(draws - 1) + ')' if draws else ''}, {action} actions; {frames:,} training "
        f"frames per run on the {'cul-de-sac' if train_kind == 'cul_de_sac' else 'train'} "
        f"maps; mean over seeds, each seed's figure in brackets. Generated by "
        f"`python recipes/se2_table.py --seeds {' '.join(map(str, seeds))} --frames {frames}"
        f"{'' if action == 'primitives' else ' --action ' + action}"
        f"{'' if train_kind == 'cul_de_sac' else ' --train-kind ' + train_kind}"
        f"{' --sampled ' + str(draws) if draws else ''}`."
    )
    return "\n".join(lines) + note


def _write_docs(path: Path, text: str, name: str = "se2-table") -> None:
    start, end = markers(name)
    page = path.read_text()
    if start not in page or end not in page:
        raise SystemExit(f"se2_table.py: {path} has no {start} ... {end} markers")
    head, rest = page.split(start, 1)
    _, tail = rest.split(end, 1)
    path.write_text(f"{head}{start}\n{text}\n{end}{tail}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--archs", nargs="+", default=list(ARCHS), choices=["ff", "lstm", "dnc", "dnc_reg"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--frames", type=int, default=30000, help="training frames per run")
    parser.add_argument("--action", default="primitives", choices=["primitives", "continuous"])
    parser.add_argument("--train-kind", default="cul_de_sac", choices=["cul_de_sac", "both"],
                        help="training maps: the cul-de-sacs only, or both kinds")
    parser.add_argument("--out", type=Path, default=REPO / "results" / "se2")
    parser.add_argument("--report-only", action="store_true", help="no training: the table only")
    parser.add_argument("--sampled", type=int, default=0, metavar="DRAWS",
                        help="also evaluate each run's best.pt DRAWS times with sampled actions "
                             "(a greedy primitive policy can lock into a turn-left/turn-right cycle)")
    parser.add_argument("--docs", type=Path, default=None, help="rewrite the table in this page")
    parser.add_argument("--marker", default="se2-table",
                        help="the page's markers: <!-- MARKER:start --> ... <!-- MARKER:end -->")
    args = parser.parse_args(argv)
    if args.frames < 160:
        parser.error(f"--frames must be >= 160 (two windows of 8 learners x 5 steps x 2 workers), got {args.frames}")
    out = args.out.absolute()
    if not args.report_only:
        for seed in args.seeds:
            for arch in args.archs:
                if not (out / f"{arch}_seed{seed}" / "eval_interp.json").is_file():
                    _run(arch, seed, args.frames, args.action, out, args.train_kind)
    if args.sampled < 0:
        parser.error(f"--sampled must be >= 0, got {args.sampled}")
    if args.sampled:
        for seed in args.seeds:
            for arch in args.archs:
                run_dir = out / f"{arch}_seed{seed}"
                if (run_dir / "eval_interp.json").is_file():
                    sampled_eval(run_dir, args.sampled)
    text = table(out, args.archs, args.seeds, args.frames, args.action, args.train_kind, args.sampled)
    (out / "table.md").write_text(text + "\n")
    print(text)
    if args.docs is not None:
        _write_docs(args.docs, text, args.marker)
        print(f"\nwrote the table into {args.docs}")


if __name__ == "__main__":
    main()
