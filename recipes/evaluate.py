"""Evaluate trained policies on the paper's test sets (§VII, Tables III–IV, Fig. 5).

    python recipes/evaluate.py runs/dnc_reg/last.pt runs/lstm/last.pt --sets both --out eval/
    python recipes/evaluate.py --expert --sets interp          # the expert as a sanity baseline

Writes into ``--out``:

- ``episodes.csv``: one row per (policy, test set, map) — success, collision, steps, the
  expert's steps, classification accuracy, A* ratio;
- ``results.csv``: the per-map-type aggregates with confidence intervals, with the paper's
  published numbers in ``paper_*`` columns where the architecture appears in the paper;
- ``results.md``: the tables in the paper's layout, ours beside the paper's;
- ``fig5_class_accuracy.png``, ``fig5_astar_ratio.png``: the metrics against obstacle
  length with every policy overlaid (extrapolation set when evaluated, else interpolation);
- ``trajectories/``: PNG (and with ``--gif`` GIF) pictures of a few cul-de-sac episodes
  per policy, entering the U and coming back out.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from memnav_rl.envs import MapSpec
from memnav_rl.evaluation import (
    EvalResult,
    comparison_markdown,
    eval_set,
    evaluate,
    write_rows_csv,
)
from memnav_rl.evaluation.paper_tables import PAPER_RESULTS, PAPER_SOURCE
from memnav_rl.evaluation.plots import (
    cul_de_sac_round_trips,
    plot_metric_vs_length,
    plot_trajectory,
    save_trajectory_gif,
)
from memnav_rl.experts import ExpertPolicy
from memnav_rl.trainers.checkpoint import load_policy

SETS = {"interp": ("interp",), "extrap": ("extrap",), "both": ("interp", "extrap")}


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="*", type=Path, help="checkpoint files (.pt)")
    parser.add_argument("--expert", action="store_true", help="also evaluate the expert itself")
    parser.add_argument("--sets", choices=sorted(SETS), default="both", help="test set(s)")
    parser.add_argument("--out", type=Path, default=Path("eval"), help="output folder")
    parser.add_argument("--seed", type=int, default=0, help="seed of the test sets")
    parser.add_argument("--batch-size", type=int, default=None, help="envs run together")
    parser.add_argument("--device", default=None, help="torch device (default: CPU)")
    parser.add_argument(
        "--trajectories", type=int, default=2, help="cul-de-sac pictures per policy and set"
    )
    parser.add_argument("--gif", action="store_true", help="also write trajectory GIFs")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch intra-op threads (default 1: the per-step tensors are small, and more "
        "threads than free cores slow every step down)",
    )
    parser.add_argument(
        "--maps",
        type=int,
        default=None,
        help="evaluate only the first N maps of each set (quick checks)",
    )
    args = parser.parse_args(argv)
    if not args.checkpoints and not args.expert:
        parser.error("give at least one checkpoint, or --expert")
    return args


def load_policies(paths: Sequence[Path], expert: bool) -> dict[str, Any]:
    """``{label: policy}``: each checkpoint labelled by its architecture (plus the file
    name when two share one); ``"expert"`` for the expert baseline."""
    policies: dict[str, Any] = {}
    for path in paths:
        policy, config = load_policy(path)
        arch = str(config["model"]["arch"])
        label = arch if arch not in policies else f"{arch}:{Path(path).stem}"
        policies[label] = policy
    if expert:
        policies["expert"] = ExpertPolicy()
    return policies


def _aggregate_rows(results: dict[str, dict[str, EvalResult]]) -> list[dict[str, Any]]:
    rows = []
    for set_name, by_label in results.items():
        for label, result in by_label.items():
            arch = label.split(":")[0]
            paper = PAPER_RESULTS[set_name].get(arch, {})
            for row in result.table():
                p = paper.get(row["kind"], {})
                rows.append(
                    {
                        "test_set": set_name,
                        "label": label,
                        **row,
                        "paper_success_pct": p.get("success_pct", ""),
                        "paper_class_acc_pct": p.get("class_acc_pct", ""),
                        "paper_astar_ratio": p.get("astar_ratio", ""),
                    }
                )
    return rows


def _markdown(results: dict[str, dict[str, EvalResult]], timings: dict[str, float]) -> str:
    parts = ["# Evaluation results", ""]
    for set_name, by_label in results.items():
        parts += [
            f"## {'Interpolation' if set_name == 'interp' else 'Extrapolation'} "
            f"({len(next(iter(by_label.values())))} maps, "
            f"{next(iter(by_label.values())).max_steps}-step limit)",
            "",
            comparison_markdown(by_label, set_name),
            "",
            f"Our numbers: success with a Wilson 95 % interval, classification accuracy (mean "
            f"of per-episode accuracies) and A* ratio (successful episodes) with a bootstrap "
            f'95 % interval over episodes. The "paper" columns are the published figures of '
            f"{PAPER_SOURCE[set_name]}, not our results.",
            "",
        ]
    parts += [
        "Wall-clock seconds per evaluation: "
        + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()),
        "",
    ]
    return "\n".join(parts)


def _pictures(
    label: str,
    set_name: str,
    result: EvalResult,
    maps: Sequence[MapSpec],
    out: Path,
    count: int,
    gif: bool,
) -> list[Path]:
    written = []
    for i in cul_de_sac_round_trips(result, count):
        e = result.episodes[i]
        stem = f"{label.replace(':', '_')}_{set_name}_{i:03d}_cul_de_sac_L{e['length']}"
        title = (
            f"{label} — {set_name}, cul-de-sac L={e['length']}: "
            f"{'success' if e['success'] else 'failure'}, {e['steps']} steps "
            f"(expert {e['expert_steps']})"
        )
        written.append(plot_trajectory(maps[i], result.trajectories[i], out / f"{stem}.png", title))
        if gif:
            written.append(
                save_trajectory_gif(maps[i], result.trajectories[i], out / f"{stem}.gif")
            )
    return written


def main(argv: Sequence[str] | None = None) -> dict[str, dict[str, EvalResult]]:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    policies = load_policies(args.checkpoints, args.expert)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)

    results: dict[str, dict[str, EvalResult]] = {}
    timings: dict[str, float] = {}
    episode_rows: list[dict[str, Any]] = []
    pictures: list[Path] = []
    for set_name in SETS[args.sets]:
        ts = eval_set(set_name, args.seed)
        maps = ts.maps[: args.maps] if args.maps else ts.maps
        results[set_name] = {}
        for label, policy in policies.items():
            t0 = time.perf_counter()
            result = evaluate(
                policy,
                maps,
                ts.max_steps,
                batch_size=args.batch_size,
                device=args.device,
                seed=args.seed,
                progress=True,
                label=f"{label} / {set_name}",
            )
            timings[f"{label}/{set_name}"] = time.perf_counter() - t0
            result.label = label
            results[set_name][label] = result
            episode_rows += [{"test_set": set_name, "label": label, **e} for e in result.episodes]
            pictures += _pictures(
                label, set_name, result, maps, out / "trajectories", args.trajectories, args.gif
            )
            head = result.table()
            print(
                f"{label:>12s} {set_name}: "
                + "; ".join(
                    f"{r['map_type']} success {r['success_pct']:.1f}% acc {r['class_acc_pct']:.1f}% "
                    f"A* {r['astar_ratio']:.3f}"
                    for r in head
                )
                + f"  ({timings[f'{label}/{set_name}']:.1f} s)"
            )

    write_rows_csv(episode_rows, out / "episodes.csv")
    write_rows_csv(_aggregate_rows(results), out / "results.csv")
    (out / "results.md").write_text(_markdown(results, timings))
    fig_set = "extrap" if "extrap" in results else "interp"
    plot_metric_vs_length(
        results[fig_set],
        "class_accuracy",
        out / "fig5_class_accuracy.png",
        title=f"Classification accuracy vs obstacle length ({fig_set})",
    )
    plot_metric_vs_length(
        results[fig_set],
        "astar_ratio",
        out / "fig5_astar_ratio.png",
        title=f"A* ratio vs obstacle length ({fig_set})",
    )
    print(
        f"wrote {out}/episodes.csv, results.csv, results.md, fig5_*.png and "
        f"{len(pictures)} trajectory pictures"
    )
    return results


if __name__ == "__main__":
    try:
        main()
    except (ValueError, FileNotFoundError) as err:
        print(f"evaluate.py: error: {err}", file=sys.stderr)
        sys.exit(2)
