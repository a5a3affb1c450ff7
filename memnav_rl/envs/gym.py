"""A Gymnasium face for one grid-world env, registered on ``import memnav_rl``.

Registered ids (each episode draws its map uniformly from the listed family):

============================== ================================================ =========
id                             maps                                             max_steps
============================== ================================================ =========
``memnav_rl/CulDeSac-v0``      the training family's cul-de-sacs (length 2–20)  200
``memnav_rl/ParallelWalls-v0`` the training family's parallel walls             200
``memnav_rl/GridNavTrain-v0``  ``map_set("train")``                             200
``memnav_rl/GridNavInterp-v0`` ``map_set("interp")``                            200
``memnav_rl/GridNavExtrap-v0`` ``map_set("extrap")``                            500
============================== ================================================ =========

Observation: the 145-vector of :class:`~memnav_rl.envs.gridnav.GridNavEnv`'s
``"observation"`` (144 lidar readings in metres, then the goal heading). Action:
``Discrete(4)`` (0 down, 1 right, 2 up, 3 left). Rewards and termination as in
``GridNavEnv``; the episode is truncated after ``max_steps`` steps. ``info`` carries
``position``, ``goal``, ``obstacle_length``, ``cul_de_sac`` and the ``map`` (a MapSpec).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar

import gymnasium
import numpy as np
import torch
from gymnasium import spaces

from memnav_rl.envs.gridnav import GridNavEnv
from memnav_rl.envs.lidar import MAX_RANGE, NUM_BEAMS
from memnav_rl.envs.maps import KINDS, MapSpec, map_set
from memnav_rl.envs.render import frame_ansi, render_frame

__all__ = ["GYM_IDS", "GridNavGymEnv", "register_envs"]

#: Gymnasium ids registered by :func:`register_envs`, with their constructor kwargs.
GYM_IDS: dict[str, dict] = {
    "memnav_rl/CulDeSac-v0": {"maps": "train", "kind": "cul_de_sac", "max_steps": 200},
    "memnav_rl/ParallelWalls-v0": {"maps": "train", "kind": "parallel_walls", "max_steps": 200},
    "memnav_rl/GridNavTrain-v0": {"maps": "train", "max_steps": 200},
    "memnav_rl/GridNavInterp-v0": {"maps": "interp", "max_steps": 200},
    "memnav_rl/GridNavExtrap-v0": {"maps": "extrap", "max_steps": 500},
}


class GridNavGymEnv(gymnasium.Env):
    """One grid-world navigation env with the Gymnasium API (``reset``/``step``/``render``).

    Args:
        maps: map-set name or list of :class:`MapSpec`; each episode draws one uniformly.
        kind: keep only the maps of this kind (``"cul_de_sac"`` or ``"parallel_walls"``).
        max_steps: steps after which an episode is truncated.
        render_mode: ``None``, ``"rgb_array"`` (``[H * cell_px, W * cell_px, 3]`` uint8 of
            the current ``H x W`` map) or ``"ansi"`` (text).
        cell_px: pixels per cell of ``"rgb_array"`` frames.

    >>> env = GridNavGymEnv("train", kind="cul_de_sac", render_mode="ansi")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, obs.dtype, info["map"].kind
    ((145,), dtype('float32'), 'cul_de_sac')
    >>> obs, reward, terminated, truncated, info = env.step(2)
    >>> reward, terminated, truncated
    (0.0, False, False)
    """

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array", "ansi"], "render_fps": 8}

    def __init__(
        self,
        maps: Sequence[MapSpec] | str = "train",
        kind: str | None = None,
        max_steps: int = 200,
        render_mode: str | None = None,
        cell_px: int = 8,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        specs = map_set(maps) if isinstance(maps, str) else list(maps)
        if kind is not None:
            if kind not in KINDS:
                raise ValueError(f"kind must be None or one of {KINDS}, got {kind!r}")
            specs = [s for s in specs if isinstance(s, MapSpec) and s.kind == kind]
        self._env = GridNavEnv(specs, batch_size=[1], max_steps=max_steps, seed=0)
        self.render_mode = render_mode
        self.cell_px = cell_px
        low = np.zeros(NUM_BEAMS + 1, dtype=np.float32)
        high = np.full(NUM_BEAMS + 1, MAX_RANGE, dtype=np.float32)
        low[-1], high[-1] = -np.pi, np.pi
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.action_space = spaces.Discrete(4)
        self._td = None
        self._path: list[tuple[int, int]] = []

    def _result(self, td) -> tuple[np.ndarray, dict]:
        self._td = td
        pos = tuple(td["position"][0].tolist())
        self._path.append(pos)
        info = {
            "position": pos,
            "goal": tuple(td["goal"][0].tolist()),
            "obstacle_length": int(td["obstacle_length"][0]),
            "cul_de_sac": bool(td["cul_de_sac"][0]),
            "map": self._env.map_specs[0],
        }
        return td["observation"][0].numpy().copy(), info

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        """Start an episode on a newly drawn map (``seed`` reseeds the map draws)."""
        super().reset(seed=seed)
        if seed is not None:
            self._env.set_seed(int(seed))
        self._path = []
        return self._result(self._env.reset())

    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Move one cell; returns ``(obs, reward, terminated, truncated, info)``."""
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        if isinstance(action, np.ndarray) and action.shape == ():
            action = action.item()
        if isinstance(action, (bool, np.bool_)) or not isinstance(action, (int, np.integer)):
            raise ValueError(f"action must be an int in 0..3, got {action!r}")
        if not 0 <= int(action) <= 3:
            raise ValueError(f"action must be an int in 0..3, got {action!r}")
        td = self._td.select(*self._env.observation_keys)
        td["action"] = torch.tensor([int(action)])
        nxt = self._env.step(td)["next"]
        obs, info = self._result(nxt)
        return (
            obs,
            float(nxt["reward"][0]),
            bool(nxt["terminated"][0]),
            bool(nxt["truncated"][0]),
            info,
        )

    def render(self) -> np.ndarray | str | None:
        """The current frame in ``render_mode`` (``None`` when it is ``None``)."""
        if self.render_mode is None or self._td is None:
            return None
        h, w = self._env.map_specs[0].shape
        grid = self._env.grid[0, :h, :w]  # the map itself, without the canvas padding
        pos, goal = self._td["position"][0], self._td["goal"][0]
        if self.render_mode == "ansi":
            return frame_ansi(grid, pos, goal, self._path[:-1])
        return render_frame(grid, pos, goal, self._td["lidar"][0], self._path[:-1], self.cell_px)


def register_envs() -> None:
    """Register :data:`GYM_IDS` with Gymnasium (idempotent)."""
    for env_id, kwargs in GYM_IDS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(
                id=env_id, entry_point="memnav_rl.envs.gym:GridNavGymEnv", kwargs=dict(kwargs)
            )
