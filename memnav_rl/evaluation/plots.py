"""Figures of paper §VII: metrics against obstacle length (Fig. 5) and driven trajectories.

:func:`plot_trajectory` draws a grid episode, :func:`plot_se2_trajectory` an SE(2) one
(beyond the paper: the continuous path over the map as the expert's lidar mapping knew
it); both are drawn with the same helpers (figure size, the path coloured by step, the
start and goal markers).

Matplotlib is an optional dependency (the ``recipes`` extra); it is imported, with the
non-interactive Agg backend, only when a figure is drawn.
"""

from __future__ import annotations

import os
import textwrap
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from memnav_rl.envs import MapSpec
from memnav_rl.evaluation.paper_tables import ARCH_NAMES, KIND_NAMES
from memnav_rl.evaluation.results import EvalResult, Trajectory
from memnav_rl.evaluation.se2_eval import SE2Trajectory

__all__ = [
    "METRIC_LABELS",
    "SE2_OUTCOMES",
    "cul_de_sac_round_trips",
    "plot_metric_vs_length",
    "plot_se2_trajectory",
    "plot_trajectory",
    "save_trajectory_gif",
]

#: The per-episode metrics that :func:`plot_metric_vs_length` draws, with axis labels.
METRIC_LABELS: dict[str, str] = {
    "class_accuracy": "Classification accuracy (%)",
    "astar_ratio": "Ratio to A* path length",
}
_KIND_MARKERS = {"parallel_walls": "o", "cul_de_sac": "x"}


def _pyplot() -> Any:
    try:
        import matplotlib
    except ImportError as err:  # optional dependency
        raise ValueError("plots need matplotlib (pip install memnav_rl[recipes])") from err
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _check_results(results: Mapping[str, EvalResult]) -> None:
    if not isinstance(results, Mapping) or not results:
        raise ValueError(
            f"results must be a non-empty mapping {{name: EvalResult}}, got {results!r}"
        )
    for name, res in results.items():
        if not isinstance(res, EvalResult):
            raise TypeError(f"results[{name!r}] must be an EvalResult, got {type(res).__name__}")


def plot_metric_vs_length(
    results: Mapping[str, EvalResult],
    metric: str,
    path: str | os.PathLike,
    title: str | None = None,
) -> Path:
    """One PNG of a per-episode metric against obstacle length, all architectures overlaid.

    Each episode is a point (``o`` parallel walls, ``x`` cul-de-sac, one colour per entry of
    ``results``); a line joins the per-length means of each entry. For ``"astar_ratio"``
    only successful episodes have a value, and the means are drawn per kind, since the two
    kinds form the separate regimes the paper discusses.

    Args:
        results: ``{arch or label: EvalResult}`` (usually on the extrapolation set).
        metric: ``"class_accuracy"`` (plotted in percent) or ``"astar_ratio"``.
        path: the PNG to write; parent folders are created.
        title: figure title (default: the metric's label).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    if metric not in METRIC_LABELS:
        raise ValueError(f"metric must be one of {sorted(METRIC_LABELS)}, got {metric!r}")
    _check_results(results)
    plt = _pyplot()
    scale = 100.0 if metric == "class_accuracy" else 1.0
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, (name, result) in enumerate(results.items()):
        colour = colours[i % len(colours)]
        display = ARCH_NAMES.get(name, name)
        for kind, marker in _KIND_MARKERS.items():
            eps = [e for e in result.episodes if e["kind"] == kind]
            xs = np.array([e["length"] for e in eps], dtype=float)
            ys = np.array([e[metric] for e in eps], dtype=float) * scale
            keep = np.isfinite(ys)
            if keep.any():
                ax.scatter(
                    xs[keep], ys[keep], s=12, marker=marker, color=colour, alpha=0.5, linewidths=0.8
                )
        key = "class_acc_pct" if metric == "class_accuracy" else "astar_ratio"
        groups = [None] if metric == "class_accuracy" else list(_KIND_MARKERS)
        for kind in groups:
            rows = result.by_length(kind)
            xs = np.array([r["length"] for r in rows], dtype=float)
            ys = np.array([r[key] for r in rows], dtype=float)
            keep = np.isfinite(ys)
            if keep.any():
                suffix = "" if kind is None else f" ({KIND_NAMES[kind]})"
                ax.plot(
                    xs[keep],
                    ys[keep],
                    color=colour,
                    linewidth=1.2,
                    linestyle="-" if kind in (None, "parallel_walls") else "--",
                    label=f"{display}{suffix}",
                )
    ax.set_xlabel("Obstacle length (m)")
    ax.set_ylabel(METRIC_LABELS[metric])
    ax.set_title(title or METRIC_LABELS[metric] + " vs obstacle length")
    if metric == "class_accuracy":
        ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    return _save(fig, path)


def _corridor(spec: MapSpec) -> tuple[set[tuple[int, int]], tuple[int, int]]:
    """The free cells inside the U and its deepest axis cell, in the built map's frame."""
    canon, _, _ = spec.build_canonical()
    top = spec.margin + 1  # canonical row of the upper wall
    wall_cols = np.nonzero(canon[top, 1:-1])[0] + 1
    c0 = int(wall_cols.min())
    label = np.zeros(canon.shape, dtype=np.int8)
    label[top + 1 : top + 1 + spec.width, c0 : c0 + spec.length] = 1
    label[spec.axis_row(), c0 + spec.length - 1] = 2
    label = np.rot90(label, k=spec.orientation // 90)  # the same turns as MapSpec.build
    inside = {(int(r), int(c)) for r, c in zip(*np.nonzero(label))}
    r, c = np.argwhere(label == 2)[0]
    return inside, (int(r), int(c))


def cul_de_sac_round_trips(result: EvalResult, count: int = 2) -> list[int]:
    """Indices of episodes that entered a cul-de-sac and came back out, longest first.

    An episode qualifies when its map is a cul-de-sac and its trajectory visits the
    corridor's deepest cell and later a cell outside the corridor — the behaviour the
    paper's memory architectures must show. Falls back to any cul-de-sac episodes.

    Args:
        result: an :class:`EvalResult` with trajectories (from :func:`evaluate`).
        count: how many indices to return at most.
    """
    if not result.trajectories:
        raise ValueError("result has no trajectories (was it read back from CSV?)")
    scored = []
    others = []
    for i, (e, traj) in enumerate(zip(result.episodes, result.trajectories)):
        if e["kind"] != "cul_de_sac":
            continue
        spec = MapSpec("cul_de_sac", e["length"], e["orientation"], width=e.get("width", 1))
        inside, deepest = _corridor(spec)
        cells = [tuple(p) for p in traj.positions.tolist()]
        reached = [t for t, c in enumerate(cells) if c == deepest]
        if reached and any(c not in inside for c in cells[reached[0] :]):
            scored.append((e["length"], bool(e["success"]), i))
        else:
            others.append((e["length"], i))
    scored.sort(key=lambda x: (x[1], x[0]), reverse=True)
    picks = [i for _, _, i in scored][:count]
    if len(picks) < count:
        picks += [i for _, i in sorted(others, reverse=True)][: count - len(picks)]
    return picks


def _trajectory_arrays(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    pos = np.asarray(traj.positions, dtype=float)
    wrong = np.asarray(traj.actions) != np.asarray(traj.expert_actions)
    return pos, wrong


def _lane_segments(pos: np.ndarray, offset: float = 0.18) -> np.ndarray:
    """``[T, 2, 2]`` (row, col) segments of a path of cells ``[T + 1, 2]``, each shifted by
    ``offset`` cells to the right of its direction of travel (drawn with row growing down)."""
    start, end = pos[:-1], pos[1:]
    d = end - start
    # Right of travel with row pointing down: (d_row, d_col) -> (d_col, -d_row).
    shift = np.stack([d[:, 1], -d[:, 0]], axis=-1) * offset
    return np.stack([start + shift, end + shift], axis=1)


def _map_axes(shape: tuple[int, int]) -> tuple[Any, Any]:
    """A figure and axes sized to a map of ``shape`` cells (at most 12 x 8 inches)."""
    plt = _pyplot()
    h, w = shape
    scale = min(12.0 / w, 8.0 / h, 0.5)
    return plt.subplots(figsize=(max(3.0, w * scale), max(2.0, h * scale + 0.6)), dpi=120)


def _draw_path(fig: Any, ax: Any, segments: np.ndarray) -> None:
    """``[T, 2, 2]`` segments in image coordinates ``(x, y)``, coloured by step (viridis),
    with a colour bar."""
    from matplotlib.collections import LineCollection

    lines = LineCollection(segments, cmap="viridis", linewidths=1.6)
    lines.set_array(np.arange(len(segments), dtype=float))
    ax.add_collection(lines)
    bar = fig.colorbar(lines, ax=ax, fraction=0.03, pad=0.01)
    bar.set_label("step", fontsize=7)
    bar.ax.tick_params(labelsize=6)


def _draw_start_goal(ax: Any, start: tuple[float, float], goal: tuple[float, float]) -> None:
    """The start (green dot) and the goal (red star), at image coordinates ``(x, y)``."""
    ax.scatter([start[0]], [start[1]], s=40, color="tab:green", zorder=4, label="start")
    ax.scatter([goal[0]], [goal[1]], s=80, marker="*", color="tab:red", zorder=4, label="goal")


def _finish(ax: Any, title: str) -> None:
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=8)


def plot_trajectory(
    spec: MapSpec,
    trajectory: Trajectory,
    path: str | os.PathLike,
    title: str | None = None,
) -> Path:
    """A PNG of one episode: the map, the driven path, start, goal, and disagreements.

    Walls are dark; the path runs from the start (green dot) and is coloured by time step;
    each move is drawn a little to the right of its direction of travel (like traffic), so
    the way into a cul-de-sac and the way back out stay apart. The goal is a red star; red
    dots mark the cells where the policy's action differed from the expert's label for
    that history.
    """
    if not isinstance(spec, MapSpec):
        raise TypeError(f"spec must be a MapSpec, got {type(spec).__name__}")
    if not isinstance(trajectory, Trajectory):
        raise TypeError(f"trajectory must be a Trajectory, got {type(trajectory).__name__}")
    grid, start, goal = spec.build()
    pos, wrong = _trajectory_arrays(trajectory)
    fig, ax = _map_axes(grid.shape)
    ax.imshow(grid, cmap="Greys", vmin=0, vmax=1.6, interpolation="nearest")
    if len(pos) > 1:
        _draw_path(fig, ax, _lane_segments(pos)[:, :, ::-1])
    if wrong.any():
        bad = pos[:-1][wrong]
        ax.scatter(bad[:, 1], bad[:, 0], s=10, color="tab:red", zorder=3, label="action ≠ expert")
        ax.legend(fontsize=6, loc="upper right")
    _draw_start_goal(ax, (start[1], start[0]), (goal[1], goal[0]))
    _finish(ax, title or f"{KIND_NAMES[spec.kind]}, length {spec.length}")
    return _save(fig, path)


#: How an SE(2) episode ended, as :func:`plot_se2_trajectory` marks it: at the goal, in a
#: wall, timed out, or timed out in a two-step cycle
#: (:func:`~memnav_rl.evaluation.ends_in_two_step_cycle`).
SE2_OUTCOMES = ("success", "collision", "time-out", "cycle")
# RGB in [0, 1] of the cells of an SE(2) picture, by what the expert's map knew of them.
_SE2_CELL_COLOURS = {
    "wall, seen": (0.12, 0.12, 0.12),
    "wall, not seen": (0.62, 0.62, 0.62),
    "free, seen": (0.80, 0.88, 0.97),
    "not seen": (1.0, 1.0, 1.0),
}
# The marker of the last pose of a failed episode: (marker, colour, size, legend).
_SE2_END_MARKERS = {
    "collision": ("X", "magenta", 70, "collision"),
    "time-out": ("s", "tab:orange", 40, "time-out"),
    "cycle": ("s", "tab:orange", 40, "time-out, two-step cycle"),
}


def _known_map_image(grid: np.ndarray, known: np.ndarray) -> np.ndarray:
    """``[H, W, 3]`` float RGB of the true walls ``grid`` ``[H, W]`` bool over the expert's
    occupancy ``known`` ``[H, W]`` (0 unknown, 1 free, 2 occupied): what it marked
    occupied, the walls it had not seen, what it marked free, the rest."""
    image = np.empty((*grid.shape, 3))
    image[...] = _SE2_CELL_COLOURS["not seen"]
    image[known == 1] = _SE2_CELL_COLOURS["free, seen"]
    image[grid & (known != 2)] = _SE2_CELL_COLOURS["wall, not seen"]
    image[known == 2] = _SE2_CELL_COLOURS["wall, seen"]
    return image


def plot_se2_trajectory(
    spec: MapSpec,
    trajectory: SE2Trajectory,
    path: str | os.PathLike,
    outcome: str,
    title: str | None = None,
) -> Path:
    """A PNG of one SE(2) episode: the true walls, what the robot had seen, its path.

    Cells are coloured by the expert's occupancy grid at the episode's end
    (``trajectory.known``, mapped from the lidar): walls it had seen are near black,
    walls it had not seen grey, cells it had seen free light blue, the cells it had not
    seen white. The path joins the robot's centres, one vertex per step, coloured by step
    as in :func:`plot_trajectory`; the start is a green dot, the goal cell's centre a red
    star; a failed episode's last pose is marked (a magenta cross for a collision, an
    orange square for a time-out, with or without a two-step cycle). World coordinates
    ``(x, y)`` are drawn at image coordinates ``(x - 0.5, y - 0.5)``, so cell ``(r, c)``
    is the image's pixel block centred at ``(c, r)``, as in the grid picture.

    Args:
        spec: the episode's map.
        trajectory: its :class:`~memnav_rl.evaluation.SE2Trajectory`
            (``evaluate_se2(...).trajectories[i]``).
        path: the PNG to write; parent folders are created.
        outcome: one of :data:`SE2_OUTCOMES`.
        title: figure title (default: the map and the outcome).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.
    """
    if not isinstance(spec, MapSpec):
        raise TypeError(f"spec must be a MapSpec, got {type(spec).__name__}")
    if not isinstance(trajectory, SE2Trajectory):
        raise TypeError(f"trajectory must be an SE2Trajectory, got {type(trajectory).__name__}")
    if outcome not in SE2_OUTCOMES:
        raise ValueError(f"outcome must be one of {SE2_OUTCOMES}, got {outcome!r}")
    grid, _, goal = spec.build()
    known = np.asarray(trajectory.known)
    if known.shape != grid.shape:
        raise ValueError(
            f"trajectory.known must have the map's shape {grid.shape}, got {known.shape}"
        )
    xy = np.asarray(trajectory.poses, dtype=float)[:, :2] - 0.5  # image coordinates
    from matplotlib.patches import Patch

    fig, ax = _map_axes(grid.shape)
    ax.imshow(_known_map_image(grid, known), interpolation="nearest")
    if len(xy) > 1:
        _draw_path(fig, ax, np.stack([xy[:-1], xy[1:]], axis=1))
    _draw_start_goal(ax, tuple(xy[0]), (goal[1], goal[0]))
    if outcome in _SE2_END_MARKERS:
        marker, colour, size, name = _SE2_END_MARKERS[outcome]
        ax.scatter([xy[-1, 0]], [xy[-1, 1]], s=size, marker=marker, color=colour, zorder=5,
                   label=name)
    h, w = grid.shape
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)  # rows grow downwards, as in the image
    handles = [Patch(facecolor=c, edgecolor="0.5", label=n) for n, c in _SE2_CELL_COLOURS.items()]
    handles += ax.get_legend_handles_labels()[0]
    # a tall map gives a narrow figure: fewer legend columns, the title wrapped to fit
    width = float(fig.get_size_inches()[0])
    ax.legend(handles=handles, fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.01),
              ncol=4 if width >= 5.0 else 2, frameon=False)
    text = title or f"{KIND_NAMES[spec.kind]}, length {spec.length}: {outcome}, {len(xy) - 1} steps"
    _finish(ax, textwrap.fill(text, max(20, int(11 * width))))
    return _save(fig, path)


def save_trajectory_gif(
    spec: MapSpec,
    trajectory: Trajectory,
    path: str | os.PathLike,
    cell_px: int = 6,
    fps: float = 15.0,
    max_frames: int = 300,
    lidar: bool = True,
) -> Path:
    """An animated GIF of one episode, drawn with the env's renderer
    (:func:`memnav_rl.envs.render.render_frame`): walls dark, trail light blue, goal
    green, robot red and, with ``lidar``, the scan's hit points in orange.

    Args:
        spec, trajectory: the map and the driven path.
        path: the ``.gif`` to write.
        cell_px: pixels per grid cell (>= 2).
        fps: frames per second.
        max_frames: at most this many frames (long episodes are subsampled evenly; the
            first and last cell are always shown).
        lidar: draw the lidar reading at each frame's cell.
    """
    from memnav_rl.envs.lidar import lidar_scan
    from memnav_rl.envs.render import render_frame, save_frames

    if isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 2:
        raise ValueError(f"max_frames must be an int >= 2, got {max_frames!r}")
    if Path(path).suffix.lower() != ".gif":
        raise ValueError(f"path must end in .gif, got {str(path)!r}")
    grid, _, goal = spec.build()
    pos = np.asarray(trajectory.positions, dtype=np.int64)
    at = np.unique(np.linspace(0, len(pos) - 1, min(len(pos), max_frames)).round().astype(int))
    scans = None
    if lidar:
        cells = torch.as_tensor(pos[at])
        grids = torch.as_tensor(grid).expand(len(at), *grid.shape)
        scans = lidar_scan(grids, cells).numpy()
    frames = [
        render_frame(
            grid,
            pos[t],
            goal,
            None if scans is None else scans[i],
            [tuple(c) for c in pos[:t]],
            cell_px,
        )
        for i, t in enumerate(at)
    ]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return save_frames(frames, path, fps=fps)


def _save(fig: Any, path: str | Path) -> Path:
    """Lay out ``fig``, write it to ``path`` (parents created), close it; returns the path."""
    plt = _pyplot()
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
