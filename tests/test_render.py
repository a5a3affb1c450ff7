"""Rendering: the pixels show walls, robot, goal, path and lidar hits where they should."""

import itertools

import numpy as np
import pytest
import torch
from PIL import Image

from memnav_rl.envs import GridNavEnv, MapSpec, lidar_scan
from memnav_rl.envs.render import COLORS, frame_ansi, render_frame, rollout_frames, save_frames

PX = 6


def _cell_color(img, r, c):
    block = img[r * PX : (r + 1) * PX, c * PX : (c + 1) * PX].reshape(-1, 3)
    colors, counts = np.unique(block, axis=0, return_counts=True)
    return tuple(int(v) for v in colors[counts.argmax()])


def test_frame_pixels_show_walls_robot_goal_and_path():
    grid, start, goal = MapSpec("cul_de_sac", 5, 90).build()
    path = [(start[0] - 1, start[1]), (start[0] - 2, start[1])]
    robot = (start[0] - 3, start[1])
    img = render_frame(grid, robot, goal, path=[start, *path], cell_px=PX)
    assert img.shape == (grid.shape[0] * PX, grid.shape[1] * PX, 3) and img.dtype == np.uint8
    for r in range(grid.shape[0]):
        for c in range(grid.shape[1]):
            if (r, c) == robot:
                want = COLORS["robot"]
            elif (r, c) == goal:
                want = COLORS["goal"]
            elif (r, c) in (start, *path):
                want = COLORS["path"]
            else:
                want = COLORS["wall"] if grid[r, c] else COLORS["free"]
            assert _cell_color(img, r, c) == want, (r, c)


def test_lidar_hits_are_drawn_on_obstacle_boundaries():
    grid, start, goal = MapSpec("cul_de_sac", 3, 0).build()
    pos = (start[0], start[1] + 3)  # just inside the corridor
    z = lidar_scan(torch.as_tensor(grid)[None], torch.tensor([pos]))[0]
    plain = render_frame(grid, pos, goal, cell_px=PX)
    img = render_frame(grid, pos, goal, lidar=z, cell_px=PX)
    changed = np.argwhere((img != plain).any(-1))
    assert len(changed) > 0
    assert (img[changed[:, 0], changed[:, 1]] == COLORS["hit"]).all()
    # every hit pixel lies within a pixel of a wall cell
    wall_px = np.repeat(np.repeat(grid, PX, 0), PX, 1)
    near = np.zeros_like(wall_px)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            near |= np.roll(np.roll(wall_px, dy, 0), dx, 1)
    assert near[changed[:, 0], changed[:, 1]].all()
    with pytest.raises(ValueError, match="lidar"):
        render_frame(grid, pos, goal, lidar=z[:10])


def test_ansi_frame():
    grid, start, goal = MapSpec("parallel_walls", 2, 0).build()
    lines = frame_ansi(grid, start, goal, path=[(start[0] - 1, start[1])]).splitlines()
    assert len(lines) == grid.shape[0] and all(len(x) == grid.shape[1] for x in lines)
    assert lines[start[0]][start[1]] == "R" and lines[goal[0]][goal[1]] == "G"
    assert lines[start[0] - 1][start[1]] == "o"
    assert all(ch == "#" for ch in lines[0])


def test_rollout_frames_and_saving(tmp_path):
    spec = MapSpec("cul_de_sac", 4, 180)
    env = GridNavEnv([spec], seed=0, max_steps=50)
    torch.manual_seed(0)
    data = env.rollout(12, break_when_any_done=False)[0]
    frames = rollout_frames(spec.build()[0], data, cell_px=4)
    assert len(frames) == 13
    # each frame shows the robot where the rollout says it is
    for t, frame in enumerate(frames[:-1]):
        r, c = data["position"][t].tolist()
        assert frame[r * 4 + 2, c * 4 + 2].tolist() == list(COLORS["robot"])
    gif = save_frames(frames, tmp_path / "run.gif")
    # Pillow merges consecutive identical frames (a collision leaves the picture unchanged)
    distinct = 1 + sum(not np.array_equal(a, b) for a, b in itertools.pairwise(frames))
    with Image.open(gif) as im:
        assert im.n_frames == distinct > 1
    png = save_frames(frames, tmp_path / "run.png")
    assert np.array_equal(np.asarray(Image.open(png).convert("RGB")), frames[-1])
    with pytest.raises(ValueError, match="path"):
        save_frames(frames, tmp_path / "run.jpg")
    with pytest.raises(ValueError, match="frames"):
        save_frames([], tmp_path / "x.png")


def test_canvas_pads_a_frame_to_a_fixed_size():
    grid, start, goal = MapSpec("parallel_walls", 3, 90).build()
    z = lidar_scan(torch.as_tensor(grid)[None], torch.tensor([start]))[0]
    alone = render_frame(grid, start, goal, z, cell_px=PX)
    canvas = (grid.shape[0] + 4, grid.shape[1] + 7)
    img = render_frame(grid, start, goal, z, cell_px=PX, canvas=canvas)
    assert img.shape == (canvas[0] * PX, canvas[1] * PX, 3)
    h, w = alone.shape[:2]
    assert np.array_equal(img[:h, :w], alone)
    assert (img[h:] == COLORS["pad"]).all() and (img[:, w:] == COLORS["pad"]).all()
    assert COLORS["pad"] not in {COLORS[k] for k in COLORS if k != "pad"}
    assert np.array_equal(render_frame(grid, start, goal, z, cell_px=PX, canvas=grid.shape), alone)
    for bad in ((grid.shape[0] - 1, grid.shape[1]), (30,), (30.0, 40), "30x40"):
        with pytest.raises(ValueError, match="canvas"):
            render_frame(grid, start, goal, cell_px=PX, canvas=bad)
