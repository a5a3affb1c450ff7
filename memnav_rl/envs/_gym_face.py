"""The Gymnasium adapter of the map-set envs: one batched env of batch size 1 (private).

:class:`~memnav_rl.envs.gym.GridNavGymEnv` and :class:`~memnav_rl.envs.se2_gym.SE2NavGymEnv`
share everything but their spaces, their action conversion and their frames: the checks
of ``render_mode``, ``kind`` and ``max_steps``, the choice of maps, the reseeding from
``np_random`` on ``reset``, the step through the TorchRL env and the ``info`` dict.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import gymnasium
import numpy as np
from tensordict import TensorDictBase

from memnav_rl._checks import _int_at_least
from memnav_rl.envs._mapset import _as_maps, _MapSetEnv
from memnav_rl.envs.maps import KINDS, MapSpec

#: The inner env's step limit when the Gymnasium face has none of its own (``max_steps=None``).
_NO_LIMIT = 2**62


class _MapSetGymEnv(gymnasium.Env):
    """One env of a :class:`~memnav_rl.envs._mapset._MapSetEnv` with the Gymnasium API.

    A subclass sets ``metadata``, builds ``self._env`` (batch size 1) from the maps and the
    limit that :meth:`_choose_maps` returns, sets its spaces, and defines ``render`` and
    ``_action_tensor(action)`` (the batched ``"action"`` tensor of one Gymnasium action,
    checked). ``self._trail`` holds one point per observation
    of the episode (:meth:`_trail_point`), for the frames.
    """

    metadata: ClassVar[dict] = {"render_modes": [], "render_fps": 8}
    _env: _MapSetEnv

    def _choose_maps(
        self,
        maps: Sequence[MapSpec] | str,
        kind: str | None,
        max_steps: int | None,
        render_mode: str | None,
    ) -> tuple[list[MapSpec], int]:
        """Check the common arguments; returns the maps of ``kind`` and the inner env's
        step limit. Sets ``render_mode``, ``max_steps`` and the episode state."""
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        if kind is not None and kind not in KINDS:
            raise ValueError(f"kind must be None or one of {KINDS}, got {kind!r}")
        _int_at_least("max_steps", max_steps, allow_none=True)
        specs = _as_maps(maps)
        if kind is not None:
            kept = [s for s in specs if s.kind == kind]
            if not kept:
                raise ValueError(
                    f"kind={kind!r} keeps none of the {len(specs)} maps of maps={maps!r}; "
                    f"their kinds are {sorted({s.kind for s in specs})}"
                )
            specs = kept
        self.max_steps = max_steps
        self.render_mode = render_mode
        self._td: TensorDictBase | None = None
        self._trail: list[Any] = []
        return specs, _NO_LIMIT if max_steps is None else int(max_steps)

    # ------------------------------------------------------------------ subclass hooks
    def _trail_point(self, td: TensorDictBase) -> Any:
        """What the frames draw of this observation's place (the grid cell by default)."""
        return tuple(td["position"][0].tolist())

    def _info(self, td: TensorDictBase, info: dict) -> dict:
        """``info`` of this observation; a subclass adds its own entries."""
        return info

    # ------------------------------------------------------------------ the Gymnasium API
    def _result(self, td: TensorDictBase) -> tuple[np.ndarray, dict]:
        self._td = td
        self._trail.append(self._trail_point(td))
        info = {
            "position": tuple(td["position"][0].tolist()),
            "goal": tuple(td["goal"][0].tolist()),
            "obstacle_length": int(td["obstacle_length"][0]),
            "cul_de_sac": bool(td["cul_de_sac"][0]),
            "map": self._env.map_specs[0],
        }
        return td["observation"][0].numpy().copy(), self._info(td, info)

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        """Start an episode on a map drawn with ``np_random`` (``seed`` reseeds it):
        ``(observation, info)``."""
        super().reset(seed=seed)
        # every draw of the inner env follows from np_random, so reset(seed=s) replays
        self._env.set_seed(int(self.np_random.integers(2**62)), static_seed=True)
        self._trail = []
        return self._result(self._env.reset())

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One step: ``(observation, reward, terminated, truncated, info)``."""
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        td = self._td.select(*self._env.observation_keys)
        td["action"] = self._action_tensor(action)
        nxt = self._env.step(td)["next"]
        obs, info = self._result(nxt)
        return (
            obs,
            float(nxt["reward"][0]),
            bool(nxt["terminated"][0]),
            bool(nxt["truncated"][0]),
            info,
        )


def _register(env_id: str, entry_point: Any, kwargs: dict, max_episode_steps: int) -> None:
    """``gymnasium.register`` unless ``env_id`` is registered already (idempotent)."""
    if env_id not in gymnasium.registry:
        gymnasium.register(
            id=env_id, entry_point=entry_point, kwargs=kwargs, max_episode_steps=max_episode_steps
        )
