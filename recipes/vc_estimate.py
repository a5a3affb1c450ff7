"""VC-dimension estimates of trained policies: the paper's Table II and Fig. 4 (§VI, §VII).

    python recipes/vc_estimate.py runs/ff/last.pt runs/lstm/last.pt runs/dnc_reg/last.pt
    python recipes/vc_estimate.py --arch ff,lstm,dnc,dnc_reg        # untrained policies

For every policy: drive 100 expert episodes on the training maps (the same episodes for
every policy), record the policy's last upstream layer Ψ ("features") and the expert's
action at each step, and estimate η_est = R²·|w₀|² per action with one-vs-all linear SVMs
(C = 1) and the smallest enclosing ball of Ψ. Writes into ``--out``:

- ``table2.md``: Table II in the paper's layout (radius per model; η_est, margin, nSV and
  training error per action), ours then the paper's; also printed;
- ``table2.csv``: one row per (model, action);
- ``fig4_pca_<model>.png``: the features projected on their two principal components,
  coloured by the expert's action (Fig. 4), and ``fig4_pca.png`` with all models side by side.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from memnav_rl.evaluation.generalization.vc import (
    ACTION_NAMES,
    VCDataset,
    VCEstimate,
    collect_vc_dataset,
    estimate_vc,
    vc_table,
)
from memnav_rl.evaluation.paper_tables import PAPER_TABLE_II
from memnav_rl.modules import ARCHS, make_policy
from memnav_rl.trainers.checkpoint import ensure_writable_dir, load_policy

PAPER_COUNTS = {"down": 492, "right": 588, "up": 600, "left": 500}


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoints", nargs="*", type=Path, help="checkpoint files (.pt)")
    parser.add_argument(
        "--arch",
        default="",
        help="comma-separated architectures to estimate untrained (ff,lstm,dnc,dnc_reg)",
    )
    parser.add_argument("--episodes", type=int, default=100, help="expert episodes (paper: 100)")
    parser.add_argument("--map-set", default="train", help="maps the episodes are drawn from")
    parser.add_argument("--seed", type=int, default=0, help="seed of the episodes (and --arch)")
    parser.add_argument("--max-steps", type=int, default=200, help="step limit per episode")
    parser.add_argument("--batch-size", type=int, default=50, help="episodes run together")
    parser.add_argument("--C", type=float, default=1.0, help="SVM slack penalty (paper: 1)")
    parser.add_argument("--out", type=Path, default=Path("vc"), help="output folder")
    parser.add_argument("--device", default=None, help="torch device (default: CPU)")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--no-plots", action="store_true", help="skip the PCA pictures")
    args = parser.parse_args(argv)
    args.arch = [a for a in args.arch.split(",") if a]
    unknown = [a for a in args.arch if a not in ARCHS]
    if unknown:
        parser.error(f"--arch takes names from {ARCHS}, got {unknown}")
    if not args.checkpoints and not args.arch:
        parser.error("give at least one checkpoint, or --arch ff,lstm,...")
    return args


def _check_values(args: argparse.Namespace) -> None:
    """ValueError naming the first option whose value cannot work (before any work starts)."""
    for name in ("episodes", "max_steps", "batch_size", "threads"):
        value = getattr(args, name)
        if value < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be an integer >= 1, got {value}")
    if not (0.0 < args.C < float("inf")):
        raise ValueError(f"--C must be a finite number > 0, got {args.C}")
    for path in args.checkpoints:
        if not path.is_file():
            raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist or is not a file")


def load_policies(paths: Sequence[Path], archs: Sequence[str], seed: int) -> dict[str, Any]:
    """``{label: policy}``: checkpoints labelled by architecture (+ file name on a clash),
    then untrained policies labelled ``<arch>-untrained``."""
    policies: dict[str, Any] = {}
    for path in paths:
        policy, config = load_policy(path)
        arch = str(config["model"]["arch"])
        policies[arch if arch not in policies else f"{arch}:{Path(path).stem}"] = policy
    for arch in archs:
        torch.manual_seed(seed)
        policies[f"{arch}-untrained"] = make_policy(arch).eval()
    return policies


def _paper_markdown() -> str:
    lines = [
        "| Model (radius) | Measure | " + " | ".join(ACTION_NAMES) + " |",
        "|---|---|" + "---|" * len(ACTION_NAMES),
    ]
    for model, (radius, cols) in PAPER_TABLE_II.items():
        lines.append(
            f"| {model} ({radius}) | η_est | "
            + " | ".join(f"{cols[a][0]:,.1f}" for a in ACTION_NAMES)
            + " |"
        )
        lines.append(
            "|  | margin | " + " | ".join(f"{cols[a][1]:.2f}" for a in ACTION_NAMES) + " |"
        )
        lines.append("|  | nSV | " + " | ".join(str(cols[a][2]) for a in ACTION_NAMES) + " |")
        lines.append(
            "|  | Training Err. (%) | "
            + " | ".join(f"{cols[a][3]:.1f}" for a in ACTION_NAMES)
            + " |"
        )
    return "\n".join(lines)


def _pca(features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(2-d projection [N, 2], explained variance ratio [2]) on the top principal axes."""
    centred = features - features.mean(axis=0)
    _, sing, vt = np.linalg.svd(centred, full_matrices=False)
    total = float((sing**2).sum()) or 1.0
    return centred @ vt[:2].T, (sing[:2] ** 2) / total


def plot_pca(datasets: dict[str, VCDataset], out: Path) -> list[Path]:
    """Fig. 4: each model's features on their first two principal components, by action."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colours = ("tab:blue", "tab:orange", "tab:green", "tab:red")
    written = []
    projections = {}
    for label, data in datasets.items():
        projections[label] = _pca(data.features.double().numpy())
    count = len(projections)
    fig_all, axes = plt.subplots(1, count, figsize=(4.2 * count, 4.2), squeeze=False)
    for ax_all, (label, (proj, ratio)) in zip(axes[0], projections.items()):
        actions = datasets[label].actions.numpy()
        fig, ax = plt.subplots(figsize=(4.8, 4.8))
        for ax_ in (ax, ax_all):
            for k, name in enumerate(ACTION_NAMES):
                mine = actions == k
                ax_.scatter(proj[mine, 0], proj[mine, 1], s=4, alpha=0.6, c=colours[k], label=name)
            ax_.set_title(f"{label}")
            ax_.set_xlabel(f"PC 1 ({100 * ratio[0]:.0f} %)")
            ax_.set_ylabel(f"PC 2 ({100 * ratio[1]:.0f} %)")
        ax.legend(markerscale=3, loc="best", fontsize=8)
        fig.tight_layout()
        safe = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in label).strip("_")
        path = out / f"fig4_pca_{safe}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)
    axes[0][0].legend(markerscale=3, loc="best", fontsize=8)
    fig_all.tight_layout()
    path = out / "fig4_pca.png"
    fig_all.savefig(path, dpi=120)
    plt.close(fig_all)
    written.append(path)
    return written


def main(argv: Sequence[str] | None = None) -> dict[str, VCEstimate]:
    args = parse_args(argv)
    _check_values(args)
    torch.set_num_threads(args.threads)
    ensure_writable_dir(args.out, "--out")  # before any work: ValueError if unwritable
    policies = load_policies(args.checkpoints, args.arch, args.seed)
    from tqdm.auto import tqdm

    estimates: dict[str, VCEstimate] = {}
    datasets: dict[str, VCDataset] = {}
    timings: dict[str, tuple[float, float]] = {}
    for label, policy in tqdm(policies.items(), desc="models", unit="model"):
        start = time.perf_counter()
        data = collect_vc_dataset(
            policy,
            episodes=args.episodes,
            map_set=args.map_set,
            seed=args.seed,
            max_steps=args.max_steps,
            batch_size=args.batch_size,
            device=args.device,
            progress=True,
        )
        collected = time.perf_counter()
        estimates[label] = estimate_vc(data.features, data.actions, C=args.C)
        timings[label] = (collected - start, time.perf_counter() - collected)
        datasets[label] = data

    first = next(iter(datasets.values()))
    counts = np.bincount(first.actions.numpy(), minlength=len(ACTION_NAMES))
    count_text = ", ".join(f"{n} {a}" for a, n in zip(ACTION_NAMES, counts.tolist()))
    paper_counts = ", ".join(f"{n} {a}" for a, n in PAPER_COUNTS.items())
    lines = [
        f"# VC-dimension estimates (Table II), C = {args.C}",
        "",
        f"Data set: {args.episodes} expert-driven episodes on the {args.map_set!r} maps "
        f"(seed {args.seed}), N = {len(first.actions)} steps: {count_text} "
        f"(paper: 2,180 — {paper_counts}).",
        "",
        "## Ours",
        "",
        vc_table(estimates),
        "",
        "| model | collect (s) | estimate (s) | ball certificate gap |",
        "|---|---|---|---|",
        *[
            f"| {label} | {t[0]:.1f} | {t[1]:.2f} | {estimates[label].ball.gap:.1e} |"
            for label, t in timings.items()
        ],
        "",
        "## Paper (Chen et al. 2017, Table II)",
        "",
        _paper_markdown(),
        "",
    ]
    markdown = "\n".join(lines)
    print(markdown, flush=True)  # the results first: a write that fails later loses nothing
    (args.out / "table2.md").write_text(markdown)
    rows = [row for label, est in estimates.items() for row in est.rows(label)]
    with (args.out / "table2.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    if not args.no_plots:
        plot_pca(datasets, args.out)
    print(f"wrote {args.out}/table2.md, table2.csv" + ("" if args.no_plots else ", fig4_pca*.png"))
    return estimates


if __name__ == "__main__":
    try:
        main(sys.argv[1:])
    except (ValueError, OSError) as err:  # bad input: one line and exit 2, as evaluate.py
        print(f"vc_estimate.py: error: {err}", file=sys.stderr)
        sys.exit(2)
