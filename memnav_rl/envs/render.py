"""Pictures of the grid world: rgb frames, text frames, and rollouts saved as PNG or GIF.

A frame shows the map (walls dark, free cells white), the path driven so far (light
blue), the goal (green), the robot (red) and the lidar's hit points (orange dots where a
beam ended on an obstacle closer than the range); a frame padded to a larger canvas
(``canvas=``) shows the rest in mid grey. Pixel ``(i, j)`` of a frame drawn with
``cell_px`` pixels per cell covers world point ``(x, y) = ((j + 0.5) / cell_px,
(i + 0.5) / cell_px)``, so the image has row 0 at the top, as the grid.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from memnav_rl.envs.lidar import MAX_RANGE, NUM_BEAMS

__all__ = ["COLORS", "frame_ansi", "render_frame", "rollout_frames", "save_frames"]

#: RGB colour of each element of a frame.
COLORS: dict[str, tuple[int, int, int]] = {
    "free": (255, 255, 255),
    "wall": (40, 40, 40),
    "path": (160, 200, 255),
    "goal": (0, 170, 0),
    "robot": (220, 30, 30),
    "hit": (255, 140, 0),
    "pad": (128, 128, 128),
}


def _np(x) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def _cell(x) -> tuple[int, int]:
    r, c = (int(v) for v in _np(x).reshape(-1)[:2])
    return r, c


def render_frame(
    grid,
    position,
    goal,
    lidar=None,
    path: Sequence | None = None,
    cell_px: int = 8,
    canvas: tuple[int, int] | None = None,
) -> np.ndarray:
    """One rgb frame, ``[H * cell_px, W * cell_px, 3]`` uint8 (``[Hc * cell_px, Wc * cell_px,
    3]`` with ``canvas=(Hc, Wc)``).

    Args:
        grid: ``[H, W]`` bool map (numpy or torch), ``True`` = wall.
        position, goal: ``(row, col)`` of the robot and of the goal.
        lidar: ``[144]`` readings in metres taken at ``position`` (optional).
        path: ``(row, col)`` cells visited so far (optional), drawn under the robot.
        cell_px: pixels per cell (>= 2).
        canvas: ``(Hc, Wc)`` cells, at least the map's size: the map is drawn at the top
            left of a frame of that many cells, the rest filled with ``COLORS["pad"]``, so
            that frames of maps of different sizes share one shape (as video writers need).

    >>> from memnav_rl.envs import MapSpec
    >>> grid, start, goal = MapSpec("cul_de_sac", 3, 0).build()
    >>> img = render_frame(grid, start, goal, cell_px=4)
    >>> img.shape, img.dtype, img[start[0] * 4 + 2, start[1] * 4 + 2].tolist()
    ((36, 64, 3), dtype('uint8'), [220, 30, 30])
    """
    if isinstance(cell_px, bool) or not isinstance(cell_px, int) or cell_px < 2:
        raise ValueError(f"cell_px must be an int >= 2, got {cell_px!r}")
    grid = _np(grid).astype(bool)
    if grid.ndim != 2:
        raise ValueError(f"grid must be [H, W], got shape {grid.shape}")
    if canvas is not None:
        ok = (
            isinstance(canvas, (tuple, list))
            and len(canvas) == 2
            and all(isinstance(n, (int, np.integer)) and not isinstance(n, bool) for n in canvas)
        )
        if not ok or canvas[0] < grid.shape[0] or canvas[1] < grid.shape[1]:
            raise ValueError(
                f"canvas must be None or (rows, cols) ints at least the grid's shape "
                f"{tuple(grid.shape)}, got {canvas!r}"
            )
    cells = np.empty((*grid.shape, 3), dtype=np.uint8)
    cells[:] = COLORS["free"]
    cells[grid] = COLORS["wall"]
    for cell in path or ():
        cells[_cell(cell)] = COLORS["path"]
    cells[_cell(goal)] = COLORS["goal"]
    cells[_cell(position)] = COLORS["robot"]
    img = np.repeat(np.repeat(cells, cell_px, axis=0), cell_px, axis=1)
    if lidar is not None:
        z = _np(lidar).astype(np.float64).reshape(-1)
        if z.shape != (NUM_BEAMS,):
            raise ValueError(f"lidar must have {NUM_BEAMS} readings, got shape {z.shape}")
        r, c = _cell(position)
        theta = np.arange(NUM_BEAMS) * 2 * math.pi / NUM_BEAMS
        hit = z < MAX_RANGE
        x = (c + 0.5 + z * np.cos(theta))[hit] * cell_px
        y = (r + 0.5 + z * np.sin(theta))[hit] * cell_px
        h, w = img.shape[:2]
        for dy in (-1, 0):
            for dx in (-1, 0):
                i = np.clip(np.round(y).astype(int) + dy, 0, h - 1)
                j = np.clip(np.round(x).astype(int) + dx, 0, w - 1)
                img[i, j] = COLORS["hit"]
    if canvas is not None:
        frame = np.empty((canvas[0] * cell_px, canvas[1] * cell_px, 3), dtype=np.uint8)
        frame[:] = COLORS["pad"]
        frame[: img.shape[0], : img.shape[1]] = img
        img = frame
    return img


def frame_ansi(grid, position, goal, path: Sequence | None = None) -> str:
    """A text frame: ``#`` wall, ``.`` free, ``o`` path, ``G`` goal, ``R`` robot.

    >>> from memnav_rl.envs import MapSpec
    >>> grid, start, goal = MapSpec("parallel_walls", 2, 0, margin=2).build()
    >>> print(frame_ansi(grid, start, goal).splitlines()[3])
    #.....##.....#
    >>> print(frame_ansi(grid, start, goal).splitlines()[4])
    #..R......G..#
    """
    grid = _np(grid).astype(bool)
    chars = np.where(grid, "#", ".").astype("<U1")
    for cell in path or ():
        chars[_cell(cell)] = "o"
    chars[_cell(goal)] = "G"
    chars[_cell(position)] = "R"
    return "\n".join("".join(row) for row in chars)


def rollout_frames(grid, data, cell_px: int = 8, lidar: bool = True) -> list[np.ndarray]:
    """Frames of one env's rollout: the first observation, then one per step.

    Args:
        grid: ``[H, W]`` bool map the rollout ran on, or ``[T, H, W]`` one per step (when
            the env was reset onto other maps during the rollout).
        data: a ``[T]`` tensordict from ``GridNavEnv.rollout`` for one env (e.g.
            ``rollout[i]``), with ``"position"``, ``"goal"``, ``"lidar"``, ``"is_init"`` and
            their ``"next"`` entries.
        cell_px: pixels per cell.
        lidar: draw the lidar's hit points.

    Returns:
        ``T + 1`` frames; the path is cleared whenever an episode starts (``"is_init"``).
    """
    grids = _np(grid).astype(bool)
    steps = data.batch_size[0]
    if grids.ndim == 2:
        grids = np.broadcast_to(grids, (steps, *grids.shape))
    frames, path = [], []

    def draw(td, g):
        pos = _cell(td["position"])
        path.append(pos)
        z = td["lidar"] if lidar else None
        frames.append(render_frame(g, pos, td["goal"], z, path[:-1], cell_px))

    for t in range(steps):
        if bool(data["is_init"][t]):
            path.clear()
        draw(data[t], grids[t])
    draw(data["next"][steps - 1], grids[steps - 1])
    return frames


def save_frames(frames: Sequence[np.ndarray], path: str | Path, fps: float = 8.0) -> Path:
    """Save frames with Pillow: an animated GIF (``.gif``) or the last frame (``.png``).

    >>> import tempfile, os
    >>> f = [np.zeros((4, 4, 3), np.uint8), np.full((4, 4, 3), 255, np.uint8)]
    >>> with tempfile.TemporaryDirectory() as d:
    ...     os.path.getsize(save_frames(f, os.path.join(d, "a.gif"))) > 0
    True
    """
    from PIL import Image

    path = Path(path)
    if not frames:
        raise ValueError("frames must hold at least one frame, got none")
    suffix = path.suffix.lower()
    if suffix == ".png":
        Image.fromarray(np.asarray(frames[-1], dtype=np.uint8)).save(path)
    elif suffix == ".gif":
        images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
        images[0].save(
            path, save_all=True, append_images=images[1:],
            duration=max(1, round(1000 / fps)), loop=0,
        )
    else:
        raise ValueError(f"path must end in .png or .gif, got {str(path)!r}")
    return path
