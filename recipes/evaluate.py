"""Evaluate trained policies on the paper's test sets (§VII, Tables III–IV, Fig. 5).

    python recipes/evaluate.py runs/dnc_reg/last.pt runs/lstm/last.pt --sets both --out eval/
    python recipes/evaluate.py --expert --sets interp          # the expert as a sanity baseline
    python recipes/evaluate.py runs/se2_lstm/checkpoints/best.pt --sets both   # an env=se2 run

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

A checkpoint trained with ``env=se2`` (its config's ``env.name``) is scored on the SE(2)
robot instead (docs/se2.md): :func:`~memnav_rl.evaluation.evaluate_se2` on
:func:`~memnav_rl.evaluation.se2_eval_set`'s maps (both kinds, the SE(2) step limits), with
the action interface and ``SE2NavEnv`` settings of the checkpoint's ``env`` section (read
by ``recipes/se2_utils.py``, the training recipe's builders). ``--out`` then holds
``episodes.csv`` (success, collision, time-out, steps, path length and ratio, agreement with
the SE(2) expert, and the expert's own run), ``results.csv`` (the per-map-type aggregates)
and ``results.md`` (``SE2EvalResult.to_markdown`` per checkpoint and set). One call scores
one robot: grid and SE(2) checkpoints together are refused, and so are the options of the
grid robot only (``--expert``, ``--gif``, ``--trajectories N`` with N > 0, ``--device``
other than ``cpu``).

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

import se2_utils  # recipes/se2_utils.py: the env=se2 builders (the script's folder is on sys.path)
import torch

from memnav_rl.envs import MapSpec
from memnav_rl.evaluation import (
    EvalResult,
    SE2EvalResult,
    comparison_markdown,
    eval_set,
    evaluate,
    evaluate_se2,
    se2_eval_set,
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
#: The robots a checkpoint can be trained on (its config's ``env.name``; none: the grid).
ROBOTS = ("grid", "se2")
#: Trajectory pictures per policy and set of a grid evaluation when ``--trajectories`` is
#: not given.
TRAJECTORIES = 2


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="*", type=Path, help="checkpoint files (.pt)")
    parser.add_argument("--expert", action="store_true", help="also evaluate the expert itself")
    parser.add_argument("--sets", choices=sorted(SETS), default="both", help="test set(s)")
    parser.add_argument("--out", type=Path, default=Path("eval"), help="output folder")
    parser.add_argument("--seed", type=int, default=0, help="seed of the test sets")
    parser.add_argument("--batch-size", type=int, default=None, help="envs run together")
    parser.add_argument("--device", default=None, help="torch device (default: CPU; grid only)")
    parser.add_argument(
        "--trajectories",
        type=int,
        default=None,  # None: not given (TRAJECTORIES for the grid; SE(2) draws none)
        help=f"cul-de-sac pictures per policy and set (default {TRAJECTORIES}; grid only)",
    )
    parser.add_argument("--gif", action="store_true", help="also write trajectory GIFs (grid only)")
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


def _load_checkpoints(paths: Sequence[Path]) -> dict[str, tuple[Path, Any, dict[str, Any]]]:
    """``{label: (path, policy, config)}``, labelled by :func:`checkpoint_labels`."""
    loaded = [load_policy(path) for path in paths]
    labels = checkpoint_labels(list(paths), [str(config["model"]["arch"]) for _, config in loaded])
    return {label: (Path(path), policy, config)
            for label, path, (policy, config) in zip(labels, paths, loaded)}


def _policies(checkpoints: dict[str, tuple[Path, Any, dict]], expert: bool) -> dict[str, Any]:
    policies: dict[str, Any] = {label: policy for label, (_, policy, _) in checkpoints.items()}
    if expert:
        policies["expert"] = ExpertPolicy()
    return policies


def load_policies(paths: Sequence[Path], expert: bool) -> dict[str, Any]:
    """``{label: policy}``: each checkpoint labelled by :func:`checkpoint_labels` (its
    architecture, plus its run when several share one); ``"expert"`` for the expert."""
    return _policies(_load_checkpoints(paths), expert)


def robot_of(path: Path, config: dict[str, Any]) -> str:
    """The robot a checkpoint was trained on: its config's ``env.name`` (``"grid"`` when
    the config has no ``env`` section, as older grid checkpoints do).

    Raises ``ValueError`` naming the checkpoint for a name outside :data:`ROBOTS`.

    >>> robot_of(Path("a.pt"), {"model": {"arch": "ff"}}), robot_of(Path("b.pt"), {"env": {"name": "se2"}})
    ('grid', 'se2')
    """
    name = (config.get("env") or {}).get("name", "grid")
    if name not in ROBOTS:
        raise ValueError(
            f"checkpoint {str(path)!r} has env.name {name!r}; evaluate.py scores {ROBOTS}"
        )
    return str(name)


def _robot(args: argparse.Namespace, checkpoints: dict[str, tuple[Path, Any, dict]]) -> str:
    """The one robot of this call (``"grid"`` for ``--expert`` alone), once the checkpoints
    and every option have been checked against it; raises ``ValueError`` naming the
    checkpoint or the option that does not fit."""
    robots = [(path, robot_of(path, config)) for path, _, config in checkpoints.values()]
    robot = robots[0][1] if robots else "grid"
    for path, other in robots:
        if other != robot:
            raise ValueError(
                f"checkpoints {str(robots[0][0])!r} (env.name {robot!r}) and {str(path)!r} "
                f"(env.name {other!r}) are for different robots; evaluate.py scores one "
                f"robot per call: give them in separate calls"
            )
    if robot != "se2":
        return robot
    # the grid robot's options: its expert baseline, its pictures, its torch device
    refused = {
        "--expert": (args.expert, "each SE(2) episode carries the SE(2) expert's own run "
                     "(expert_success, expert_steps, expert_path_length)"),
        "--gif": (args.gif, "the trajectory pictures are drawn for grid episodes"),
        f"--trajectories {args.trajectories}": (
            bool(args.trajectories), "the trajectory pictures are drawn for grid episodes"),
        f"--device {args.device}": (args.device not in (None, "cpu"),
                                    "the SE(2) evaluation runs on the CPU"),
    }
    for option, (given, why) in refused.items():
        if given:
            raise ValueError(
                f"{option} is for grid checkpoints only, got it with the SE(2) checkpoint "
                f"{str(robots[0][0])!r} ({why}); leave it out"
            )
    for path, _, config in checkpoints.values():
        try:
            se2_utils.check_env(config["env"])
        except ValueError as err:  # utils.ConfigError: the key, the value, what is accepted
            raise ValueError(f"checkpoint {str(path)!r}: {err}") from None
    return robot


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
    return "\n".join([*parts, _timings_line(timings), ""])


def _timings_line(timings: dict[str, float]) -> str:
    return "Wall-clock seconds per evaluation: " + ", ".join(
        f"{k} {v:.1f}" for k, v in timings.items()
    )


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


def _se2_markdown(
    results: dict[str, dict[str, SE2EvalResult]], timings: dict[str, float]
) -> str:
    parts = ["# Evaluation results: the SE(2) robot", ""]
    for set_name, by_label in results.items():
        first = next(iter(by_label.values()))
        parts += [
            f"## {'Interpolation' if set_name == 'interp' else 'Extrapolation'} "
            f"({len(first)} maps, {first.max_steps}-step limit)",
            "",
        ]
        for label, result in by_label.items():
            parts += [f"### {label} ({result.action})", "", result.to_markdown(), ""]
        parts += [
            "Greedy actions, each map once. Success with a Wilson 95 % interval; collision and "
            "time-out (neither goal nor collision within the limit) as shares of the "
            "episodes; path ratio (the path over the SE(2) expert's own path on the map) and "
            "time to goal over the successful episodes; agreement with the expert's label on "
            "the policy's own trajectory, the mean of the episodes' shares.",
            "",
        ]
    return "\n".join([*parts, _timings_line(timings), ""])


def _main_se2(
    args: argparse.Namespace, out: Path, checkpoints: dict[str, tuple[Path, Any, dict]]
) -> dict[str, dict[str, SE2EvalResult]]:
    """Every SE(2) checkpoint on the SE(2) test sets: the tables printed, then the files."""
    results: dict[str, dict[str, SE2EvalResult]] = {}
    timings: dict[str, float] = {}
    episode_rows: list[dict[str, Any]] = []
    aggregate_rows: list[dict[str, Any]] = []
    for set_name in SETS[args.sets]:
        test = se2_eval_set(set_name, args.seed)
        maps = list(test.maps[: args.maps] if args.maps else test.maps)
        results[set_name] = {}
        for label, (_, policy, config) in checkpoints.items():
            env_cfg = config["env"]
            t0 = time.perf_counter()
            result = evaluate_se2(
                policy,
                maps,
                test.max_steps,
                action=se2_utils.action_of(env_cfg),
                env_kwargs=se2_utils.env_kwargs(env_cfg),
                batch_size=args.batch_size,
                seed=args.seed,
                label=label,
            )
            timings[f"{label}/{set_name}"] = time.perf_counter() - t0
            results[set_name][label] = result
            where = {"test_set": set_name, "label": label, "action": result.action}
            episode_rows += [{**where, **e} for e in result.episodes]
            aggregate_rows += [{**where, **row} for row in result.table()]
            print(
                f"{label:>12s} {set_name}: "
                + "; ".join(
                    f"{r['kind']} success {100 * r['success']:.1f}% collision "
                    f"{100 * r['collision']:.1f}% time-out {100 * r['truncated']:.1f}% "
                    f"path ratio {r['path_ratio']:.3f} agreement {100 * r['agreement']:.1f}%"
                    for r in result.table()
                )
                + f"  ({timings[f'{label}/{set_name}']:.1f} s)"
            )
    markdown = _se2_markdown(results, timings)
    print("\n" + markdown, flush=True)  # the results first, then the files
    write_rows_csv(episode_rows, out / "episodes.csv")
    write_rows_csv(aggregate_rows, out / "results.csv")
    (out / "results.md").write_text(markdown)
    print(f"wrote {out}/episodes.csv, results.csv, results.md")
    return results


def main(
    argv: Sequence[str] | None = None,
) -> dict[str, dict[str, EvalResult]] | dict[str, dict[str, SE2EvalResult]]:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    out: Path = ensure_writable_dir(args.out, "--out")  # before any evaluation
    checkpoints = _load_checkpoints(args.checkpoints)
    if _robot(args, checkpoints) == "se2":  # every option checked before any evaluation
        return _main_se2(args, out, checkpoints)
    policies = _policies(checkpoints, args.expert)
    trajectories = TRAJECTORIES if args.trajectories is None else args.trajectories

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
                label, set_name, result, maps, out / "trajectories", trajectories, args.gif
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
