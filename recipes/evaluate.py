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

Each checkpoint is labelled by its architecture; when several share one, by architecture,
run and file (``dnc_reg:<run>/best`` for ``runs/<run>/checkpoints/best.pt``), or by the
path as given if that is still ambiguous. The same checkpoint given twice is refused.
``--out`` is checked for writing before any evaluation, and the tables are printed
before the files are written. Errors are one line on stderr, with exit code 2.
"""

from __future__ import annotations

import argparse
import re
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
from memnav_rl.trainers.checkpoint import ensure_writable_dir, load_policy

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


def _run_name(path: Path) -> str:
    """The run a checkpoint belongs to: ``<run>`` of ``<run>/checkpoints/<file>``, else
    the folder holding the file."""
    parent = path.absolute().parent
    return parent.parent.name if parent.name == "checkpoints" else parent.name


def checkpoint_labels(paths: Sequence[Path], archs: Sequence[str]) -> list[str]:
    """One label per checkpoint: ``arch`` when no other checkpoint shares the arch, else
    ``arch:<run>/<file stem>``, else (still ambiguous) ``arch:<path as given>``.

    Raises ``ValueError`` naming the checkpoint given twice when two labels still collide.

    >>> checkpoint_labels([Path("runs/a/checkpoints/best.pt"), Path("runs/b/checkpoints/best.pt"),
    ...                    Path("runs/a/checkpoints/best.pt").with_name("last.pt"), Path("x/ff.pt")],
    ...                   ["dnc_reg", "dnc_reg", "dnc_reg", "ff"])
    ['dnc_reg:a/best', 'dnc_reg:b/best', 'dnc_reg:a/last', 'ff']
    """
    labels = []
    for path, arch in zip(paths, archs):
        same = [Path(p) for p, a in zip(paths, archs) if a == arch]
        if len(same) == 1:
            labels.append(arch)
            continue
        run_labels = [f"{_run_name(p)}/{p.stem}" for p in same]
        mine = f"{_run_name(Path(path))}/{Path(path).stem}"
        labels.append(f"{arch}:{mine}" if run_labels.count(mine) == 1 else f"{arch}:{path}")
    for i, label in enumerate(labels):
        if label in labels[:i]:
            first = labels.index(label)
            raise ValueError(
                f"checkpoints {str(paths[first])!r} and {str(paths[i])!r} get the same label "
                f"{label!r} (the same file given twice?); give each checkpoint once"
            )
    return labels


def load_policies(paths: Sequence[Path], expert: bool) -> dict[str, Any]:
    """``{label: policy}``: each checkpoint labelled by :func:`checkpoint_labels` (its
    architecture, plus its run when several share one); ``"expert"`` for the expert."""
    loaded = [load_policy(path) for path in paths]
    labels = checkpoint_labels(list(paths), [str(config["model"]["arch"]) for _, config in loaded])
    policies: dict[str, Any] = {label: policy for label, (policy, _) in zip(labels, loaded)}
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
        safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", label)
        stem = f"{safe}_{set_name}_{i:03d}_cul_de_sac_L{e['length']}"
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
    out: Path = ensure_writable_dir(args.out, "--out")  # before any evaluation
    policies = load_policies(args.checkpoints, args.expert)

    results: dict[str, dict[str, EvalResult]] = {}
    timings: dict[str, float] = {}
    episode_rows: list[dict[str, Any]] = []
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

    markdown = _markdown(results, timings)
    print("\n" + markdown, flush=True)  # the results first, then the files
    write_rows_csv(episode_rows, out / "episodes.csv")
    write_rows_csv(_aggregate_rows(results), out / "results.csv")
    (out / "results.md").write_text(markdown)
    pictures: list[Path] = []
    for set_name in SETS[args.sets]:
        ts = eval_set(set_name, args.seed)
        maps = ts.maps[: args.maps] if args.maps else ts.maps
        for label, result in results[set_name].items():
            pictures += _pictures(
                label, set_name, result, maps, out / "trajectories", args.trajectories, args.gif
            )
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
    except (ValueError, OSError) as err:  # FileNotFoundError, PermissionError, ...
        print(f"evaluate.py: error: {err}", file=sys.stderr)
        sys.exit(2)
