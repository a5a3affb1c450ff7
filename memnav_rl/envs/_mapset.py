"""The frame every map-set env stands on: the canvas, the map draws, resets and specs (private).

:class:`~memnav_rl.envs.gridnav.GridNavEnv` and :class:`~memnav_rl.envs.se2.SE2NavEnv`
differ only in how the robot moves and what it senses. What they share lives here:

- ``B`` envs, each on its own :class:`~memnav_rl.envs.maps.MapSpec`; every map at the
  top-left of one common canvas ``[H, W]`` (the largest map size), the rest wall;
- each new episode's map is drawn with the env's generator (``sampling="random"``) or
  taken in turn (``"cycle"``: env ``i`` runs ``maps[(i + k B) % len(maps)]`` at its
  ``k``-th reset), for all envs at once or for those named by ``"_reset"``;
- the episode constants ``"goal"``, ``"obstacle_length"``, ``"cul_de_sac"``, the step
  counter ``"step_count"``, ``"is_init"`` and the truncation at ``max_steps``, with their
  specs.

A subclass builds its own static tables (:meth:`_build_canvas` gives it the built maps),
its observation (:meth:`_observe`), the start pose of a new episode (:meth:`_assign`,
after :meth:`_draw`) and the motion (``_step``, ending in :meth:`_step_result`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Categorical, Composite
from torchrl.envs import EnvBase

from memnav_rl.envs.maps import MapSpec, map_set

#: Accepted values of ``sampling=``.
_SAMPLINGS = ("random", "cycle")


def _as_maps(maps: Sequence[MapSpec] | MapSpec | str) -> list[MapSpec]:
    """A map-set name (built with seed 0), one :class:`MapSpec` or a non-empty sequence
    of them, as a list; anything else raises ``ValueError``."""
    if isinstance(maps, str):
        return map_set(maps)
    if isinstance(maps, MapSpec):
        return [maps]
    maps = list(maps)
    if not maps or not all(isinstance(m, MapSpec) for m in maps):
        raise ValueError(
            "maps must be a map-set name or a non-empty sequence of MapSpec, got "
            f"{[type(m).__name__ for m in maps] if maps else maps!r}"
        )
    return maps


class _State:
    """The per-env dynamic state (a plain holder: no ``nn.Module`` attribute machinery on
    the hot path).

    ``map_idx`` [B] map of each env, ``resets`` [B] resets so far, ``step_count`` [B, 1],
    and the episode constants ``goal`` [B, 2], ``length`` [B, 1], ``cul`` [B, 1] of the
    current maps. Subclasses add their robot's state in their own ``__slots__``.
    """

    __slots__ = ("cul", "goal", "length", "map_idx", "resets", "step_count")


class _MapSetEnv(EnvBase):
    """Batched env over a set of :class:`MapSpec` maps on one canvas (see the module doc).

    Args:
        maps: a list of :class:`MapSpec` or a map-set name.
        batch_size: ``[B]``.
        max_steps: step limit per episode (an int, or one per env).
        device: torch device (CPU by default).
        seed: seed of the env's generator (``None``: drawn from torch's global RNG).
        sampling: ``"random"`` or ``"cycle"``.

    The subclass's ``__init__`` calls this one, builds its tables and specs, then
    :meth:`_start` with its state holder. It defines ``_assign(mask)`` (a new episode where
    ``mask`` [B] is True: :meth:`_draw`, then its robot's start), ``_observe()`` (a fresh
    dict of the ``[B, ...]`` observation entries) and ``_step``.
    """

    batch_locked = True

    def __init__(
        self,
        maps: Sequence[MapSpec] | str,
        batch_size: Sequence[int] | torch.Size,
        max_steps: int | Sequence[int],
        device: torch.device | str | None,
        seed: int | None,
        sampling: str,
    ) -> None:
        batch_size = torch.Size(batch_size)
        if len(batch_size) != 1 or batch_size[0] < 1:
            raise ValueError(f"batch_size must be [B] with B >= 1, got {list(batch_size)}")
        if sampling not in _SAMPLINGS:
            raise ValueError(f"sampling must be one of {_SAMPLINGS}, got {sampling!r}")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
            raise ValueError(f"seed must be None or an int, got {seed!r}")
        super().__init__(device=device if device is not None else "cpu", batch_size=batch_size)
        self._maps = _as_maps(maps)
        self.sampling = sampling
        self._max_steps = self._as_max_steps(max_steps, batch_size[0])

    # ----------------------------------------------------------------- construction
    def _as_max_steps(self, max_steps: int | Sequence[int], n_env: int) -> torch.Tensor:
        """``[B, 1]`` int64 step limits from one int or ``B`` of them."""
        if isinstance(max_steps, (int, np.integer)):
            values = [max_steps] * n_env
        elif isinstance(max_steps, (str, bytes)) or not hasattr(max_steps, "__iter__"):
            values = []  # refused below, with the value named
        else:
            values = [v.item() if isinstance(v, torch.Tensor) else v for v in max_steps]
        if len(values) != n_env or any(
            isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1 for v in values
        ):
            raise ValueError(
                f"max_steps must be an int >= 1 or {n_env} such ints, got {max_steps!r}"
            )
        return torch.tensor(values, dtype=torch.int64, device=self.device).unsqueeze(-1)

    def _build_canvas(self) -> tuple[list[tuple[np.ndarray, tuple, tuple]], np.ndarray]:
        """Build every map; set :attr:`canvas_shape`, ``_canvases`` ``[M, H, W]`` bool and
        the per-map episode constants ``_goals`` ``[M, 2]``, ``_lengths``, ``_culs``
        ``[M, 1]``. Returns the built ``(grid, start, goal)`` of each map and the canvases
        as numpy."""
        built = [spec.build() for spec in self._maps]
        h = max(g.shape[0] for g, _, _ in built)
        w = max(g.shape[1] for g, _, _ in built)
        self.canvas_shape = (h, w)
        canvases = np.ones((len(built), h, w), dtype=np.bool_)
        for m, (grid, _, _) in enumerate(built):
            canvases[m, : grid.shape[0], : grid.shape[1]] = grid
        dev = self.device
        self._canvases = torch.as_tensor(canvases, device=dev)
        self._goals = torch.as_tensor(np.array([g for _, _, g in built], dtype=np.int64), device=dev)
        self._lengths = torch.as_tensor([s.length for s in self._maps], device=dev).unsqueeze(-1)
        self._culs = torch.as_tensor([s.cul_de_sac for s in self._maps], device=dev).unsqueeze(-1)
        return built, canvases

    def _episode_specs(self) -> dict[str, Bounded | Binary]:
        """Specs of the keys every map-set env writes after its sensor readings."""
        bs, dev = self.batch_size, self.device
        h, w = self.canvas_shape
        cell_high = torch.tensor([h - 1, w - 1], dtype=torch.int64)
        return {
            "position": Bounded(0, cell_high.expand(*bs, 2), (*bs, 2), dev, torch.int64),
            "goal": Bounded(0, cell_high.expand(*bs, 2), (*bs, 2), dev, torch.int64),
            "obstacle_length": Bounded(1, max(s.length for s in self._maps), (*bs, 1), dev,
                                       torch.int64),
            "cul_de_sac": Binary(1, (*bs, 1), dev, torch.bool),
            "step_count": Bounded(0, int(self._max_steps.max()), (*bs, 1), dev, torch.int64),
            "is_init": Binary(1, (*bs, 1), dev, torch.bool),
        }

    def _set_reward_and_done_specs(self, dtype: torch.dtype) -> None:
        bs, dev = self.batch_size, self.device
        self.reward_spec = Bounded(-1.0, 1.0, (*bs, 1), dev, dtype)
        self.full_done_spec = Composite(
            done=Categorical(2, (*bs, 1), dev, torch.bool),
            terminated=Categorical(2, (*bs, 1), dev, torch.bool),
            truncated=Categorical(2, (*bs, 1), dev, torch.bool),
            shape=bs,
            device=dev,
        )

    def _start(self, seed: int | None, state: _State) -> None:
        """Seed the generator, take ``state`` (its robot fields already set) and start
        every env's first episode; the first ``reset()`` is then reset number 0."""
        self._gen = torch.Generator(device=self.device)
        self._set_seed(seed)
        n_env, dev = self.batch_size[0], self.device
        state.map_idx = torch.zeros(n_env, dtype=torch.int64, device=dev)
        state.resets = torch.zeros(n_env, dtype=torch.int64, device=dev)
        state.step_count = torch.zeros(n_env, 1, dtype=torch.int64, device=dev)
        self._s = state
        self._env_arange = torch.arange(n_env, device=dev)
        self._assign(torch.ones(n_env, dtype=torch.bool, device=dev))
        self._s.resets.zero_()

    # ----------------------------------------------------------------- public state
    @property
    def maps(self) -> list[MapSpec]:
        """The maps episodes are drawn from."""
        return list(self._maps)

    @property
    def map_specs(self) -> list[MapSpec]:
        """The :class:`MapSpec` each env currently runs (length ``B``)."""
        return [self._maps[i] for i in self._s.map_idx.tolist()]

    @property
    def map_index(self) -> torch.Tensor:
        """``[B]`` int64: index into :attr:`maps` of each env's current map."""
        return self._s.map_idx.clone()

    @property
    def grid(self) -> torch.Tensor:
        """``[B, H, W]`` bool: each env's current map on the common canvas (padding = wall)."""
        return self._canvases[self._s.map_idx]

    # ----------------------------------------------------------------- episodes
    def _draw(self, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """New maps where ``mask`` [B] is True: count the reset, zero the step counter and
        load the episode constants. Returns ``(drawn, idx)`` ``[B]``: the map drawn for
        every env (the subclass draws its start from it) and each env's map now.

        The subclass's :meth:`_assign` calls this first, then draws anything else from
        the generator, so that the draws keep their order: maps, then the rest.
        """
        s = self._s
        n_env, n_maps = self.batch_size[0], len(self._maps)
        if self.sampling == "random":
            drawn = torch.randint(n_maps, (n_env,), generator=self._gen, device=self.device)
        else:
            drawn = (self._env_arange + s.resets * n_env) % n_maps
        s.resets = s.resets + mask
        idx = torch.where(mask, drawn, s.map_idx)
        s.map_idx = idx
        s.step_count = torch.where(mask[:, None], 0, s.step_count)
        s.goal = self._goals[idx]
        s.length = self._lengths[idx]
        s.cul = self._culs[idx]
        return drawn, idx

    def _observe_after_reset(self, mask: torch.Tensor, partial: bool) -> dict[str, torch.Tensor]:
        """The observation after :meth:`_assign` (``partial``: only ``mask`` envs moved);
        an env whose sensor is costly reads only the envs that moved."""
        return self._observe()

    def _pack(self, out: dict[str, torch.Tensor]) -> TensorDictBase:
        # every value is a fresh tensor of the right batch size and device, built above;
        # the unchecked constructor skips per-key validation on this hot path
        return TensorDict._new_unsafe(out, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        partial = mask is not None
        if mask is None:
            mask = torch.ones(self.batch_size, dtype=torch.bool, device=self.device)
        else:
            mask = mask.reshape(self.batch_size)
        self._assign(mask)
        out = self._observe_after_reset(mask, partial)
        false = torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device)
        out.update(is_init=~false, done=false, terminated=false, truncated=false)
        return self._pack(out)

    def _step_result(self, reward: torch.Tensor, terminated: torch.Tensor) -> TensorDictBase:
        """The step's output once the robots moved: observation, ``reward`` ``[B, 1]``,
        ``terminated`` ``[B, 1]`` and the truncation at ``max_steps``."""
        truncated = (self._s.step_count >= self._max_steps) & ~terminated
        out = self._observe()
        out.update(
            reward=reward,
            done=terminated | truncated,
            terminated=terminated,
            truncated=truncated,
            is_init=torch.zeros_like(terminated),
        )
        return self._pack(out)

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.randint(0, 2**62, ()).item())
        self._gen.manual_seed(int(seed))
