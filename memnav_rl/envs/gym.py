"""A Gymnasium face for one grid-world env, registered on ``import memnav_rl``.

Registered ids (each episode draws its map uniformly from the listed family; the limit is
the registered ``max_episode_steps``, enforced by Gymnasium's ``TimeLimit`` wrapper):

============================== ================================================ =========
id                             maps                                             limit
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
``GridNavEnv``. ``info`` carries ``position``, ``goal``, ``obstacle_length``,
``cul_de_sac`` and the ``map`` (a MapSpec).

Randomness follows Gymnasium's convention: every map draw comes from ``self.np_random``,
so ``reset(seed=s)`` makes what follows reproducible and an env never seeded draws from
fresh OS entropy (the sub-envs of an unseeded ``gymnasium.make_vec`` are independent).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar

import numpy as np
import torch
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec

from memnav_rl._checks import _int_at_least
from memnav_rl.envs._gym_face import _MapSetGymEnv, _register
from memnav_rl.envs.gridnav import GridNavEnv
from memnav_rl.envs.lidar import MAX_RANGE, NUM_BEAMS
from memnav_rl.envs.maps import MapSpec
from memnav_rl.envs.render import frame_ansi, render_frame

__all__ = ["GYM_IDS", "GridNavGymEnv", "register_envs"]

#: Gymnasium ids registered by :func:`register_envs`, each with the keyword arguments of
#: ``gymnasium.register``: the constructor ``kwargs`` and the ``max_episode_steps``.
GYM_IDS: dict[str, dict] = {
    "memnav_rl/CulDeSac-v0": {
        "kwargs": {"maps": "train", "kind": "cul_de_sac"}, "max_episode_steps": 200,
    },
    "memnav_rl/ParallelWalls-v0": {
        "kwargs": {"maps": "train", "kind": "parallel_walls"}, "max_episode_steps": 200,
    },
    "memnav_rl/GridNavTrain-v0": {"kwargs": {"maps": "train"}, "max_episode_steps": 200},
    "memnav_rl/GridNavInterp-v0": {"kwargs": {"maps": "interp"}, "max_episode_steps": 200},
    "memnav_rl/GridNavExtrap-v0": {"kwargs": {"maps": "extrap"}, "max_episode_steps": 500},
}


class GridNavGymEnv(_MapSetGymEnv):
    """One grid-world navigation env with the Gymnasium API (``reset``/``step``/``render``).

    Args:
        maps: map-set name or list of :class:`MapSpec`; each episode draws one uniformly
            (from ``np_random``: ``reset(seed=s)`` reseeds the draws).
        kind: keep only the maps of this kind (``"cul_de_sac"`` or ``"parallel_walls"``).
        max_steps: steps after which an episode is truncated; ``None``: no limit of its
            own (the registered ids use ``None`` and Gymnasium's ``TimeLimit`` truncates).
        render_mode: ``None``, ``"rgb_array"`` or ``"ansi"`` (text of the current map).
            An rgb frame is ``[Hc * cell_px, Wc * cell_px, 3]`` uint8 with ``Hc x Wc`` the
            largest map size of ``maps`` (the env's canvas), the same for every episode:
            the current map at the top left, the rest in ``COLORS["pad"]``.
        cell_px: pixels per cell of ``"rgb_array"`` frames (an int >= 2).

    Every argument is checked here; a bad one raises ``ValueError`` naming it.

    >>> env = GridNavGymEnv("train", kind="cul_de_sac", render_mode="ansi")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape, obs.dtype, info["map"].kind
    ((145,), dtype('float32'), 'cul_de_sac')
    >>> obs, reward, terminated, truncated, info = env.step(2)
    >>> reward, terminated, truncated
    (0.0, False, False)
    """

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array", "ansi"], "render_fps": 8}
    _spec: EnvSpec | None = None

    def __init__(
        self,
        maps: Sequence[MapSpec] | str = "train",
        kind: str | None = None,
        max_steps: int | None = 200,
        render_mode: str | None = None,
        cell_px: int = 8,
    ) -> None:
        _int_at_least("cell_px", cell_px, 2)
        specs, limit = self._choose_maps(maps, kind, max_steps, render_mode)
        # seed 0 only for the draw at construction: reset() reseeds from np_random
        self._env = GridNavEnv(specs, batch_size=[1], max_steps=limit, seed=0)
        self.cell_px = int(cell_px)
        low = np.zeros(NUM_BEAMS + 1, dtype=np.float32)
        high = np.full(NUM_BEAMS + 1, MAX_RANGE, dtype=np.float32)
        low[-1], high[-1] = -np.pi, np.pi
        self.observation_space = spaces.Box(low, high, dtype=np.float32)
        self.action_space = spaces.Discrete(4)

    @property
    def spec(self) -> EnvSpec | None:
        """The ``EnvSpec`` ``gymnasium.make`` built this env from (``None`` otherwise)."""
        return self._spec

    @spec.setter
    def spec(self, value: EnvSpec | None) -> None:
        # gymnasium.make sets the spec right after construction, with the make kwargs
        if value is not None and value.id in GYM_IDS:
            given = (value.kwargs or {}).get("max_steps")
            if given is not None:
                limit = GYM_IDS[value.id]["max_episode_steps"]
                raise ValueError(
                    f"max_steps={given!r} given to gymnasium.make({value.id!r}): the registered "
                    f"ids leave the step limit to Gymnasium's TimeLimit "
                    f"(max_episode_steps={limit}), which would truncate first; pass "
                    f"max_episode_steps={given!r} instead"
                )
        self._spec = value

    def _action_tensor(self, action: object) -> torch.Tensor:
        """``[1]`` int64 from an int (or 0-d array) in 0..3: one cell down, right, up, left."""
        if isinstance(action, np.ndarray) and action.shape == ():
            action = action.item()
        if isinstance(action, (bool, np.bool_)) or not isinstance(action, (int, np.integer)):
            raise ValueError(f"action must be an int in 0..3, got {action!r}")
        if not 0 <= int(action) <= 3:
            raise ValueError(f"action must be an int in 0..3, got {action!r}")
        return torch.tensor([int(action)])

    def render(self) -> np.ndarray | str | None:
        """The current frame in ``render_mode`` (``None`` when it is ``None``)."""
        if self.render_mode is None or self._td is None:
            return None
        h, w = self._env.map_specs[0].shape
        grid = self._env.grid[0, :h, :w]  # the map itself, without the canvas padding
        pos, goal = self._td["position"][0], self._td["goal"][0]
        if self.render_mode == "ansi":
            return frame_ansi(grid, pos, goal, self._trail[:-1])
        return render_frame(
            grid, pos, goal, self._td["lidar"][0], self._trail[:-1], self.cell_px,
            canvas=self._env.canvas_shape,
        )


def register_envs() -> None:
    """Register :data:`GYM_IDS` with Gymnasium (idempotent)."""
    for env_id, entry in GYM_IDS.items():
        # no limit of the env's own: the TimeLimit of max_episode_steps truncates
        _register(env_id, "memnav_rl.envs.gym:GridNavGymEnv",
                  {**entry["kwargs"], "max_steps": None}, entry["max_episode_steps"])
