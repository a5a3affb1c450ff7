"""A Gymnasium face and rendering for the SE(2) robot, registered on ``import memnav_rl``.

Registered ids (each episode draws its map uniformly from the listed family; Gymnasium's
``TimeLimit`` truncates at ``max_episode_steps``):

================================ ================================================ =========
id                               maps                                             max steps
================================ ================================================ =========
``memnav_rl/SE2CulDeSac-v0``     the training family's cul-de-sacs (length 2–20)  400
``memnav_rl/SE2ParallelWalls-v0`` the training family's parallel walls            400
``memnav_rl/SE2NavTrain-v0``     ``map_set("train")``                             400
``memnav_rl/SE2NavInterp-v0``    ``map_set("interp")``                            400
``memnav_rl/SE2NavExtrap-v0``    ``map_set("extrap")``                            1500
================================ ================================================ =========

Observation: the ``[146]`` ``"observation"`` of :class:`~memnav_rl.envs.se2.SE2NavEnv`
(144 lidar readings, goal distance, goal bearing). Action: ``Box([0, −ω_max], [v_max,
ω_max])`` for ``action="continuous"`` (the default), ``Discrete(7)`` motion primitives for
``action="primitives"`` (``gymnasium.make(id, action="primitives")``). ``info`` carries
``pose``, ``position``, ``goal``, ``obstacle_length``, ``cul_de_sac`` and the ``map``.
Step budgets: the expert needs at most 131 steps on train, 125 on interp, 730 on extrap.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import torch
from gymnasium import spaces
from tensordict import TensorDictBase

from memnav_rl.envs._gym_face import _MapSetGymEnv, _register
from memnav_rl.envs.maps import MapSpec
from memnav_rl.envs.se2 import SE2NavEnv

__all__ = ["SE2_GYM_IDS", "SE2NavGymEnv", "register_se2_envs", "render_se2_frame"]

#: Gymnasium ids registered by :func:`register_se2_envs`, with their constructor kwargs.
SE2_GYM_IDS: dict[str, dict] = {
    "memnav_rl/SE2CulDeSac-v0": {"maps": "train", "kind": "cul_de_sac", "max_episode_steps": 400},
    "memnav_rl/SE2ParallelWalls-v0": {
        "maps": "train", "kind": "parallel_walls", "max_episode_steps": 400,
    },
    "memnav_rl/SE2NavTrain-v0": {"maps": "train", "max_episode_steps": 400},
    "memnav_rl/SE2NavInterp-v0": {"maps": "interp", "max_episode_steps": 400},
    "memnav_rl/SE2NavExtrap-v0": {"maps": "extrap", "max_episode_steps": 1500},
}

_COLORS = {
    "wall": (60, 60, 60), "free": (245, 245, 245), "goal": (40, 170, 60), "robot": (220, 30, 30),
    "trail": (40, 90, 220), "beam": (250, 160, 40), "heading": (255, 255, 255),
}


def _disc(img: np.ndarray, cx: float, cy: float, radius: float, color) -> None:
    """Fill the pixels whose centre lies within ``radius`` pixels of ``(cx, cy)``."""
    h, w = img.shape[:2]
    r0, r1 = max(0, int(cy - radius)), min(h, int(cy + radius) + 2)
    c0, c1 = max(0, int(cx - radius)), min(w, int(cx + radius) + 2)
    yy, xx = np.mgrid[r0:r1, c0:c1]
    inside = (xx + 0.5 - cx) ** 2 + (yy + 0.5 - cy) ** 2 <= radius * radius
    img[r0:r1, c0:c1][inside] = color


def _segment(img: np.ndarray, x0: float, y0: float, x1: float, y1: float, color) -> None:
    """Draw the segment by sampling it every half pixel."""
    n = max(2, int(2 * math.hypot(x1 - x0, y1 - y0)) + 1)
    xs = np.clip(np.linspace(x0, x1, n).astype(int), 0, img.shape[1] - 1)
    ys = np.clip(np.linspace(y0, y1, n).astype(int), 0, img.shape[0] - 1)
    img[ys, xs] = color


def render_se2_frame(
    grid: np.ndarray | torch.Tensor,
    pose: Sequence[float],
    goal: Sequence[int],
    lidar: Sequence[float] | None = None,
    trail: Sequence[Sequence[float]] | None = None,
    robot_radius: float = 0.25,
    cell_px: int = 16,
) -> np.ndarray:
    """One rgb frame ``[H * cell_px, W * cell_px, 3]`` uint8 of the SE(2) robot on its map.

    Args:
        grid: ``[H, W]`` bool map, ``True`` = wall (row 0 at the top: ``y`` grows downward).
        pose: ``(x, y, θ)`` of the robot in metres.
        goal: ``(row, col)`` goal cell.
        lidar: ``[K]`` readings in metres taken at ``pose`` (beam ``k`` at
            ``θ + k · 360° / K``), drawn as segments to their hit points (optional).
        trail: ``(x, y)`` (or poses) visited so far, drawn as dots (optional).
        robot_radius: disc radius in metres.
        cell_px: pixels per cell (an int >= 4).

    >>> grid, start, goal = MapSpec("cul_de_sac", 3, 0).build()
    >>> img = render_se2_frame(grid, (start[1] + 0.5, start[0] + 0.5, 0.0), goal, cell_px=8)
    >>> img.shape, img[start[0] * 8 + 4, start[1] * 8 + 2].tolist()
    ((72, 128, 3), [220, 30, 30])
    """
    if isinstance(cell_px, bool) or not isinstance(cell_px, int) or cell_px < 4:
        raise ValueError(f"cell_px must be an int >= 4, got {cell_px!r}")
    g = grid.detach().cpu().numpy() if isinstance(grid, torch.Tensor) else np.asarray(grid)
    if g.ndim != 2:
        raise ValueError(f"grid must be [H, W], got shape {g.shape}")
    x, y, theta = (float(v) for v in pose)
    px = cell_px
    img = np.where(g[..., None], np.array(_COLORS["wall"], np.uint8),
                   np.array(_COLORS["free"], np.uint8))
    img = np.ascontiguousarray(np.repeat(np.repeat(img, px, axis=0), px, axis=1))
    gr, gc = (int(v) for v in goal)
    _disc(img, (gc + 0.5) * px, (gr + 0.5) * px, 0.4 * px, _COLORS["goal"])
    if lidar is not None:
        readings = np.asarray(lidar, dtype=np.float64).reshape(-1)
        angles = theta + np.arange(len(readings)) * (2 * math.pi / len(readings))
        for d, a in zip(readings, angles):
            _segment(img, x * px, y * px, (x + d * math.cos(a)) * px, (y + d * math.sin(a)) * px,
                     _COLORS["beam"])
    if trail is not None:
        for p in trail:
            _disc(img, float(p[0]) * px, float(p[1]) * px, max(1.0, 0.08 * px), _COLORS["trail"])
    _disc(img, x * px, y * px, robot_radius * px, _COLORS["robot"])
    _segment(img, x * px, y * px, (x + robot_radius * math.cos(theta)) * px,
             (y + robot_radius * math.sin(theta)) * px, _COLORS["heading"])
    return img


class SE2NavGymEnv(_MapSetGymEnv):
    """One SE(2) navigation env with the Gymnasium API (``reset``/``step``/``render``).

    Args:
        maps: map-set name or list of :class:`MapSpec`; each episode draws one uniformly
            (``reset(seed=s)`` reseeds the draws).
        kind: keep only the maps of this kind.
        max_steps: steps after which the env itself truncates; ``None`` (the registered
            ids): no limit of its own, Gymnasium's ``TimeLimit`` truncates.
        action: ``"continuous"`` or ``"primitives"``.
        render_mode: ``None`` or ``"rgb_array"`` (:func:`render_se2_frame` with the beams
            and the trail of the episode).
        cell_px: pixels per cell of the frames.
        **env_kwargs: passed to :class:`~memnav_rl.envs.se2.SE2NavEnv` (``dt``, ``v_max``,
            ``w_max``, ``robot_radius``, ``goal_radius``, ``start_heading``, ...).

    >>> env = SE2NavGymEnv("train", kind="cul_de_sac", render_mode="rgb_array")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, obs.dtype, info["map"].kind
    ((146,), dtype('float32'), 'cul_de_sac')
    >>> obs, reward, terminated, truncated, info = env.step(np.array([1.0, 0.0], np.float32))
    >>> reward, terminated, truncated, env.render().shape[2]
    (0.0, False, False, 3)
    """

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 8}

    def __init__(
        self,
        maps: Sequence[MapSpec] | str = "train",
        kind: str | None = None,
        max_steps: int | None = None,
        action: str = "continuous",
        render_mode: str | None = None,
        cell_px: int = 16,
        **env_kwargs: Any,
    ) -> None:
        specs, limit = self._choose_maps(maps, kind, max_steps, render_mode)
        # seed 0 only for the draw at construction: reset() reseeds from np_random
        self._env = SE2NavEnv(specs, batch_size=[1], seed=0, action=action, max_steps=limit,
                              **env_kwargs)
        self.cell_px = cell_px
        if render_mode is not None:
            render_se2_frame(np.zeros((1, 1), bool), (0.5, 0.5, 0.0), (0, 0), cell_px=cell_px)
        e = self._env
        k = e.num_beams
        low = np.zeros(k + 2, np.float32)
        high = np.full(k + 2, e.max_range, np.float32)
        high[k] = math.hypot(*e.canvas_shape)
        low[k + 1], high[k + 1] = -np.pi, np.pi
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        if action == "continuous":
            self.action_space = spaces.Box(
                np.array([0.0, -e.w_max], np.float32), np.array([e.v_max, e.w_max], np.float32),
                dtype=np.float32,
            )
        else:
            self.action_space = spaces.Discrete(len(e.primitives))

    @property
    def env(self) -> SE2NavEnv:
        """The batched TorchRL env underneath (batch size 1)."""
        return self._env

    def _trail_point(self, td: TensorDictBase) -> tuple[float, float]:
        pose = td["pose"][0].tolist()
        return pose[0], pose[1]

    def _info(self, td: TensorDictBase, info: dict) -> dict:
        return {"pose": np.asarray(td["pose"][0].tolist(), np.float32), **info}

    def _action_tensor(self, action: Any) -> torch.Tensor:
        """``[1, 2]`` float32 ``(v, ω)`` (continuous) or ``[1]`` int64 (a primitive)."""
        if self._env.action_mode == "continuous":
            return torch.as_tensor(np.asarray(action, np.float32).reshape(1, 2))
        return torch.tensor([int(action)], dtype=torch.int64)

    def render(self) -> np.ndarray | None:
        """The current frame (``render_mode="rgb_array"``), else ``None``."""
        if self.render_mode is None or self._td is None:
            return None
        td = self._td
        return render_se2_frame(
            self._env.grid[0], td["pose"][0].tolist(), td["goal"][0].tolist(),
            lidar=td["lidar"][0].tolist(), trail=self._trail,
            robot_radius=self._env.robot_radius, cell_px=self.cell_px,
        )


def register_se2_envs() -> None:
    """Register :data:`SE2_GYM_IDS` with Gymnasium (idempotent)."""
    for env_id, kwargs in SE2_GYM_IDS.items():
        kw = dict(kwargs)
        limit = kw.pop("max_episode_steps")
        _register(env_id, SE2NavGymEnv, kw, limit)
