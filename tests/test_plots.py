"""Tests of memnav_rl.evaluation.plots: Fig. 5 curves, trajectory pictures (grid and SE(2)),
episode choice."""

import math

import numpy as np
import pytest
import torch
from PIL import Image
from tensordict.nn import TensorDictModule

from memnav_rl.envs import MapSpec
from memnav_rl.evaluation.plots import (
    _corridor,
    cul_de_sac_round_trips,
    plot_metric_vs_length,
    plot_se2_trajectory,
    plot_trajectory,
    save_trajectory_gif,
)
from memnav_rl.evaluation.results import EvalResult, Trajectory


def _episode(kind, length, acc, ratio, orientation=0):
    return dict(
        index=0,
        kind=kind,
        length=length,
        orientation=orientation,
        width=1,
        success=not math.isnan(ratio),
        collision=math.isnan(ratio),
        truncated=False,
        steps=10,
        expert_steps=10,
        expert_success=True,
        agree_steps=int(10 * acc),
        class_accuracy=acc,
        astar_ratio=ratio,
    )


def _result(shift=0.0):
    eps = [
        _episode(
            k,
            L,
            min(1.0, 0.5 + shift + L / 300),
            1.0 + (L / 100 if k == "parallel_walls" else -L / 200),
        )
        for L in range(20, 121, 10)
        for k in ("parallel_walls", "cul_de_sac")
    ]
    eps.append(_episode("cul_de_sac", 50, 0.3, math.nan))
    return EvalResult(eps, max_steps=500)


@pytest.mark.parametrize("metric", ["class_accuracy", "astar_ratio"])
def test_metric_vs_length_png(tmp_path, metric):
    path = plot_metric_vs_length(
        {"lstm": _result(), "dnc_reg": _result(0.2)}, metric, tmp_path / "sub" / f"{metric}.png"
    )
    img = np.asarray(Image.open(path).convert("RGB"))
    assert img.shape[0] > 200 and img.shape[1] > 300
    # Something besides the white background and black axes was drawn (the coloured series).
    colourful = (img.max(-1).astype(int) - img.min(-1).astype(int)) > 80
    assert colourful.sum() > 200


def _drawn_figure(monkeypatch, *args):
    """Call plot_metric_vs_length and return the Figure it saved (before it is closed)."""
    return _recorded_figure(monkeypatch, lambda: plot_metric_vs_length(*args))[0]


def _recorded_figure(monkeypatch, draw):
    """Run ``draw()``; return the one Figure it saved (before it is closed) and what it returned."""
    from matplotlib.figure import Figure

    saved = []
    original = Figure.savefig

    def record(fig, *a, **k):
        saved.append(fig)
        return original(fig, *a, **k)

    monkeypatch.setattr(Figure, "savefig", record)
    out = draw()
    assert len(saved) == 1
    return saved[0], out


def test_astar_ratio_plot_draws_the_ratios_and_their_per_kind_means(tmp_path, monkeypatch):
    # _result(): the ratio is 1 + L/100 on parallel walls and 1 - L/200 on cul-de-sacs,
    # L = 20..120; the failed cul-de-sac episode at L = 50 has no ratio and is not drawn.
    ax = _drawn_figure(monkeypatch, {"lstm": _result()}, "astar_ratio", tmp_path / "r.png").axes[0]
    lengths = np.arange(20, 121, 10, dtype=float)
    want = {"parallel_walls": 1 + lengths / 100, "cul_de_sac": 1 - lengths / 200}
    lines = {line.get_label(): line for line in ax.get_lines()}
    assert set(lines) == {"LSTM (Parallel Walls)", "LSTM (Cul-de-sac)"}
    for kind, name in (("parallel_walls", "Parallel Walls"), ("cul_de_sac", "Cul-de-sac")):
        np.testing.assert_allclose(lines[f"LSTM ({name})"].get_xdata(), lengths)
        np.testing.assert_allclose(lines[f"LSTM ({name})"].get_ydata(), want[kind])
    points = np.concatenate([c.get_offsets() for c in ax.collections])
    expected = np.concatenate([np.stack([lengths, want[k]], 1) for k in want])
    np.testing.assert_allclose(points[np.lexsort(points.T)], expected[np.lexsort(expected.T)])
    assert ax.get_ylabel() == "Ratio to A* path length"


def test_class_accuracy_plot_draws_percentages_and_the_mean_over_both_kinds(tmp_path, monkeypatch):
    # _result(): accuracy 0.5 + L/300 for both kinds, plus 0.3 for the failed U at L = 50
    ax = _drawn_figure(monkeypatch, {"lstm": _result()}, "class_accuracy", tmp_path / "a.png").axes[0]
    lengths = np.arange(20, 121, 10, dtype=float)
    mean = 100 * (0.5 + lengths / 300)
    mean[lengths == 50] = 100 * (2 * (0.5 + 50 / 300) + 0.3) / 3
    (line,) = ax.get_lines()
    assert line.get_label() == "LSTM"
    np.testing.assert_allclose(line.get_ydata(), mean)
    points = np.concatenate([c.get_offsets() for c in ax.collections])
    assert len(points) == 2 * len(lengths) + 1 and points[:, 1].min() == pytest.approx(30.0)


def test_metric_vs_length_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="metric"):
        plot_metric_vs_length({"a": _result()}, "success", tmp_path / "x.png")
    with pytest.raises(ValueError, match="results"):
        plot_metric_vs_length({}, "astar_ratio", tmp_path / "x.png")
    with pytest.raises(TypeError, match="EvalResult"):
        plot_metric_vs_length({"a": [1]}, "astar_ratio", tmp_path / "x.png")


@pytest.mark.parametrize("orientation", [0, 90, 180, 270])
@pytest.mark.parametrize("kind", ["cul_de_sac", "parallel_walls"])
def test_corridor_cells_lie_between_the_walls(kind, orientation):
    spec = MapSpec(kind, 6, orientation)
    grid, start, goal = spec.build()
    inside, deepest = _corridor(spec)
    assert len(inside) == spec.length
    assert deepest in inside
    for r, c in inside:
        assert not grid[r, c]
        # Narrow corridor: walls on both sides across the axis.
        across = ((r - 1, c), (r + 1, c)) if start[0] == goal[0] else ((r, c - 1), (r, c + 1))
        assert all(grid[a] for a in across)
    # The deepest cell is the corridor cell farthest from the start.
    far = max(inside, key=lambda p: abs(p[0] - start[0]) + abs(p[1] - start[1]))
    assert far == deepest
    if kind == "cul_de_sac":  # closed end right behind it
        step = np.sign(np.subtract(goal, start))
        assert grid[tuple(np.add(deepest, step))]


def _straight(spec, cells):
    pos = np.array(cells)
    moves = pos[1:] - pos[:-1]
    lookup = {(1, 0): 0, (0, 1): 1, (-1, 0): 2, (0, -1): 3}
    actions = np.array([lookup[tuple(m)] for m in moves])
    return Trajectory(pos, actions, actions.copy())


def test_round_trips_are_chosen_first():
    short, long_ = MapSpec("cul_de_sac", 3, 0), MapSpec("cul_de_sac", 5, 0)
    _, start, _ = short.build()
    # Round trip in the short U: in to its deepest cell (4, 8) and back out to the start.
    enter = [(4, c) for c in range(3, 9)]
    assert enter[0] == start and _corridor(short)[1] == enter[-1]
    round_trip = _straight(short, enter + enter[-2::-1])
    # Long U: goes in but only halfway, then stops.
    halfway = _straight(long_, [(4, c) for c in range(3, 8)])
    res = EvalResult(
        [
            _episode("cul_de_sac", 5, 1.0, math.nan),
            _episode("parallel_walls", 3, 1.0, 1.0),
            _episode("cul_de_sac", 3, 1.0, 1.0),
        ],
        max_steps=200,
        trajectories=[halfway, _straight(short, [(4, 3), (4, 4)]), round_trip],
    )
    assert cul_de_sac_round_trips(res, 1) == [2]
    assert cul_de_sac_round_trips(res, 3) == [2, 0]  # fallback: other cul-de-sacs, never walls
    with pytest.raises(ValueError, match="trajectories"):
        cul_de_sac_round_trips(EvalResult(res.episodes, max_steps=200), 1)


def test_trajectory_png_and_gif(tmp_path):
    spec = MapSpec("cul_de_sac", 3, 0)
    cells = [(4, c) for c in range(3, 9)]
    traj = _straight(spec, cells + cells[-2::-1])
    traj = Trajectory(
        traj.positions, traj.actions, np.where(np.arange(len(traj.actions)) == 2, 3, traj.actions)
    )
    png = plot_trajectory(spec, traj, tmp_path / "t.png")
    assert Image.open(png).size[0] > 100
    gif = save_trajectory_gif(spec, traj, tmp_path / "t.gif", cell_px=4)
    im = Image.open(gif)
    assert im.n_frames == len(traj.positions)
    assert im.size == (spec.shape[1] * 4, spec.shape[0] * 4)
    # Frame t shows the robot (red) at cell t of the path.
    for t in (0, 5, len(traj.positions) - 1):
        im.seek(t)
        frame = np.asarray(im.convert("RGB"))
        r, c = traj.positions[t]
        assert frame[r * 4 + 2, c * 4 + 2].tolist() == [220, 30, 30]
    short = save_trajectory_gif(spec, traj, tmp_path / "s.gif", cell_px=4, max_frames=3)
    assert Image.open(short).n_frames == 3
    with pytest.raises(ValueError, match="gif"):
        save_trajectory_gif(spec, traj, tmp_path / "s.png")
    with pytest.raises(TypeError, match="MapSpec"):
        plot_trajectory("map", traj, tmp_path / "u.png")


def _saved_figure(monkeypatch, draw):
    """Run ``draw()`` and return the Figure it saved (before it is closed) and the PNG."""
    fig, png = _recorded_figure(monkeypatch, draw)
    return fig, np.asarray(Image.open(png).convert("RGB")).astype(int)


def _pixel(fig, image, xy):
    """The PNG's pixel at image coordinates ``xy`` of the figure's first axes."""
    x, y = fig.axes[0].transData.transform(xy)
    return image[round(image.shape[0] - y), round(x)]


def _close(pixel, rgb, tol=12):
    return np.abs(np.asarray(pixel) - np.asarray(rgb)).max() <= tol


def test_se2_picture_shows_the_known_map_the_path_start_goal_and_the_end(tmp_path, monkeypatch):
    from matplotlib.colors import to_rgb

    from memnav_rl.evaluation import evaluate_se2
    from memnav_rl.evaluation.plots import _SE2_CELL_COLOURS
    from memnav_rl.experts import SE2ExpertPolicy

    spec = MapSpec("cul_de_sac", 5, 90)
    result = evaluate_se2(SE2ExpertPolicy("primitives"), [spec], 300)
    traj, ep = result.trajectories[0], result.episodes[0]
    assert ep["success"]
    fig, img = _saved_figure(
        monkeypatch, lambda: plot_se2_trajectory(spec, traj, tmp_path / "a" / "e.png", "success"))
    grid, _, goal = spec.build()
    rgb = {name: (255 * np.asarray(c)).round() for name, c in _SE2_CELL_COLOURS.items()}
    assert _close(_pixel(fig, img, (goal[1], goal[0])), 255 * np.asarray(to_rgb("tab:red")))
    xy = traj.poses[:, :2] - 0.5
    assert _close(_pixel(fig, img, xy[0]), 255 * np.asarray(to_rgb("tab:green")))
    # every cell whose centre is a cell away from the path and the markers shows what the
    # expert's map knew of it, against the true walls
    seen = set()
    for r, c in np.ndindex(grid.shape):
        if np.hypot(xy[:, 0] - c, xy[:, 1] - r).min() < 1.0 or abs(r - goal[0]) + abs(c - goal[1]) < 2:
            continue
        known = traj.known[r, c]
        name = ("wall, seen" if known == 2 else "wall, not seen" if grid[r, c]
                else "free, seen" if known == 1 else "not seen")
        assert _close(_pixel(fig, img, (c, r)), rgb[name], tol=3), (r, c, name)
        seen.add(name)
    assert seen == set(rgb)  # each kind of cell was checked somewhere
    # a vertex half-way along the path shows the path's colour (viridis, by step), no cell's
    mid = len(xy) // 2
    pixel = _pixel(fig, img, xy[mid])
    assert all(not _close(pixel, c, tol=20) for c in rgb.values())
    assert Image.open(tmp_path / "a" / "e.png").size[0] > 200


def test_se2_picture_marks_where_a_collision_ended(tmp_path, monkeypatch):
    from memnav_rl.evaluation import evaluate_se2

    spec = MapSpec("cul_de_sac", 4, 0)
    straight = TensorDictModule(lambda obs: torch.zeros(obs.shape[0], dtype=torch.long),
                                ["observation"], ["action"])
    result = evaluate_se2(straight, [spec], 300)
    traj = result.trajectories[0]
    assert result.episodes[0]["collision"]
    fig, img = _saved_figure(
        monkeypatch, lambda: plot_se2_trajectory(spec, traj, tmp_path / "c.png", "collision"))
    end = traj.poses[-1, :2] - 0.5
    assert _close(_pixel(fig, img, end), (255, 0, 255))  # the magenta cross
    # the robot drove straight along the corridor's axis into the closed end: the cell
    # ahead of its last centre is the U's end wall, which it had seen
    grid, _, _ = spec.build()
    r, c = int(traj.poses[-1, 1]), int(traj.poses[-1, 0]) + 1
    assert grid[r, c] and traj.known[r, c] == 2
    with pytest.raises(ValueError, match=r"outcome must be one of \('success', .*got 'crash'"):
        plot_se2_trajectory(spec, traj, tmp_path / "x.png", "crash")
    with pytest.raises(TypeError, match="SE2Trajectory"):
        plot_se2_trajectory(spec, "path", tmp_path / "x.png", "collision")
    with pytest.raises(ValueError, match=r"trajectory\.known must have the map's shape"):
        plot_se2_trajectory(MapSpec("cul_de_sac", 6, 0), traj, tmp_path / "x.png", "collision")
