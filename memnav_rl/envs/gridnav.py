"""The batched grid-world navigation environment of the paper (§III, §VI-A), as a TorchRL env.

Each of the ``B`` environments runs its own U-obstacle map (:class:`~memnav_rl.envs.maps.MapSpec`);
all maps sit at the top-left of one common canvas ``[H, W]`` (the largest map size of
``maps``, fixed at construction), the rest of the canvas being wall. The robot moves one
cell per step (0 down = row + 1, 1 right = col + 1, 2 up = row - 1, 3 left = col - 1) and
observes a 144-beam lidar scan plus the goal heading.

Rewards and termination (DESIGN.md): moving into a wall is a collision — reward -1, the
episode is terminated and the robot stays in the cell it tried to leave; reaching the goal
gives +1 and terminates; every other step gives 0. An episode that reaches ``max_steps``
steps without terminating is truncated.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite

from memnav_rl.envs._mapset import _MapSetEnv, _State
from memnav_rl.envs.lidar import MAX_RANGE, NUM_BEAMS, _trace, beam_table, lidar_scan
from memnav_rl.envs.maps import MapSpec

__all__ = ["ACTIONS", "FLOAT_DTYPES", "LIDAR_CACHE_BYTES", "GridNavEnv"]

#: ``(d_row, d_col)`` of each action, in the paper's order: down, right, up, left.
ACTIONS: tuple[tuple[int, int], ...] = ((1, 0), (0, 1), (-1, 0), (0, -1))
#: With ``lidar_cache=None`` the per-cell observation table is built when it needs at
#: most this many bytes; otherwise the lidar is traced at every step.
LIDAR_CACHE_BYTES: int = 128 * 2**20

#: The dtypes ``GridNavEnv(dtype=...)`` accepts for its floating-point entries.
FLOAT_DTYPES: tuple[torch.dtype, ...] = (torch.float32, torch.float64, torch.float16, torch.bfloat16)


class GridNavEnv(_MapSetEnv):
    """Batched U-obstacle navigation with lidar (paper §VI-A); every env on its own map.

    Args:
        maps: a list of :class:`MapSpec` or a map-set name (``"train"``, ``"interp"``,
            ``"extrap"``, built with seed 0).
        batch_size: ``[B]``, the number of environments.
        max_steps: step limit per episode (an int, or one per env), after which the
            episode is truncated.
        device: torch device of every tensor (any device; CPU by default).
        seed: seed of the map-drawing generator (``None``: drawn from torch's global RNG).
        sampling: ``"random"`` draws each new episode's map uniformly from ``maps`` with
            the env's generator; ``"cycle"`` gives env ``i`` the map
            ``maps[(i + k * B) % len(maps)]`` at its ``k``-th reset.
        lidar_cache: ``True`` precomputes the observation of every cell of every map (a
            gather per step), ``False`` traces the beams at every step, ``None`` caches
            when the table needs at most :data:`LIDAR_CACHE_BYTES`. Both give identical
            readings.
        dtype: dtype of every floating-point entry (``"lidar"``, ``"goal_heading"``,
            ``"observation"``, ``"reward"``) and of their specs, one of
            :data:`FLOAT_DTYPES`; e.g. ``torch.float64`` for a policy moved with
            ``.to(torch.float64)``. The values are the float32 env's, rounded once to
            ``dtype`` (the lidar is traced in float32).

    Specs (``B`` = batch size; ``H, W`` = canvas size; float = ``dtype``, float32 by
    default):

    - observation: ``"lidar"`` ``[B, 144]`` float metres in ``[0, 5]``;
      ``"goal_heading"`` ``[B, 1]`` float ``atan2(y - y_g, x - x_g)`` in ``[-π, π]``;
      ``"observation"`` ``[B, 145]`` lidar then heading; ``"position"``, ``"goal"``
      ``[B, 2]`` int64 ``(row, col)``; ``"obstacle_length"`` ``[B, 1]`` int64 and
      ``"cul_de_sac"`` ``[B, 1]`` bool (episode constants); ``"step_count"`` ``[B, 1]``
      int64; ``"is_init"`` ``[B, 1]`` bool, True on reset, False after a step.
    - action: ``"action"`` ``[B]`` int64, ``Categorical(4)``. Anything else (another shape,
      dtype or value) raises ``ValueError``.
    - reward ``[B, 1]`` float in ``{-1, 0, 1}``; ``"done"``, ``"terminated"``,
      ``"truncated"`` ``[B, 1]`` bool.

    Partial resets: ``env.reset(td)`` with ``td["_reset"]`` ``[B, 1]`` bool resets only
    those envs (each gets a new map by ``sampling``) and leaves the others untouched.
    ``env.set_seed(s)`` makes everything that follows bit-identical for a given action
    sequence. ``env.grid`` is the ``[B, H, W]`` bool map of every env (padding = wall),
    ``env.map_specs`` the :class:`MapSpec` each env currently runs.

    >>> from memnav_rl.envs import GridNavEnv, MapSpec
    >>> env = GridNavEnv([MapSpec("cul_de_sac", 4, 0), MapSpec("parallel_walls", 6, 90)],
    ...                  batch_size=[2], sampling="cycle", seed=0)
    >>> td = env.reset()
    >>> td["observation"].shape, td["position"].tolist(), td["goal"].tolist()
    (torch.Size([2, 145]), [[4, 3], [14, 4]], [[4, 13], [3, 4]])
    >>> td["action"] = torch.tensor([1, 2])      # right, up: both toward the corridor
    >>> td = env.step(td)
    >>> td["next", "position"].tolist(), td["next", "reward"].squeeze(-1).tolist()
    ([[4, 4], [13, 4]], [0.0, 0.0])
    """

    def __init__(
        self,
        maps: Sequence[MapSpec] | str,
        batch_size: Sequence[int] | torch.Size = (1,),
        max_steps: int | Sequence[int] = 200,
        device: torch.device | str | None = None,
        seed: int | None = None,
        sampling: str = "random",
        lidar_cache: bool | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        if lidar_cache not in (None, True, False):
            raise ValueError(f"lidar_cache must be None, True or False, got {lidar_cache!r}")
        if not isinstance(dtype, torch.dtype) or dtype not in FLOAT_DTYPES:
            raise ValueError(
                f"dtype must be one of {', '.join(map(str, FLOAT_DTYPES))} (a torch.dtype), "
                f"got {dtype!r}"
            )
        self._dtype = dtype
        super().__init__(maps, batch_size, max_steps, device, seed, sampling)
        self._build_static(lidar_cache)
        self._make_specs()
        state = _GridState()
        state.cell = torch.zeros(self.batch_size[0], dtype=torch.int64, device=self.device)
        self._start(seed, state)

    # ----------------------------------------------------------------- construction
    def _build_static(self, lidar_cache: bool | None) -> None:
        """Everything that does not change during a run, indexed by a global cell id.

        Map ``m``'s cell ``(r, c)`` has the global id ``cell_offsets[m] + r * W_m + c``. The
        dynamics are tables over ``id * 4 + action``: the id after the move (the same id on
        a collision) and the reward (-1 collision, +1 goal, 0 otherwise).
        """
        built, _ = self._build_canvas()
        sizes = [g.size for g, _, _ in built]
        offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        positions, nexts, rewards = [], [], []
        for m, (grid, _, goal) in enumerate(built):
            pos, nxt, rew = _transitions(grid, goal)
            positions.append(pos)
            nexts.append(nxt + offsets[m])
            rewards.append(rew)
        dev = self.device
        as_t = functools.partial(torch.as_tensor, device=dev)
        self._canvas_flat = self._canvases.reshape(-1)
        self._cell_pos = as_t(np.concatenate(positions))
        self._next_cell = as_t(np.concatenate(nexts))
        self._cell_reward = as_t(np.concatenate(rewards)).to(self._dtype)
        self._start_cells = as_t(
            [offsets[m] + s[0] * g.shape[1] + s[1] for m, (g, s, _) in enumerate(built)]
        )
        self._beams = beam_table(device=dev)
        if lidar_cache is None:
            itemsize = torch.empty((), dtype=self._dtype).element_size()
            lidar_cache = sum(sizes) * (NUM_BEAMS + 1) * itemsize <= LIDAR_CACHE_BYTES
        self._obs_table = self._observation_table(built, offsets) if lidar_cache else None

    def _observation_table(self, built: list, offsets: np.ndarray) -> torch.Tensor:
        """``[number of cells, 145]`` in ``dtype``: the observation at every free cell of every
        map (rows of wall cells are zero; no robot ever stands there), computed in float32."""
        _canonical_lidars([dataclasses.replace(s, orientation=0) for s in self._maps])
        rows = []
        for m, spec in enumerate(self._maps):
            lidar = torch.as_tensor(_map_lidar(spec), device=self.device)
            ids = slice(int(offsets[m]), int(offsets[m]) + built[m][0].size)
            heading = _heading(self._cell_pos[ids], self._goals[m].expand(len(lidar), 2))
            rows.append(torch.cat([lidar, heading], dim=-1))
        return torch.cat(rows).to(self._dtype)

    def _make_specs(self) -> None:
        bs = self.batch_size
        dev, dt = self.device, self._dtype
        # bounds in float32, then rounded to dtype as the values are (float32's pi exceeds
        # float64's, so a float64 bound of math.pi would refuse the heading pi)
        obs_low = torch.zeros(NUM_BEAMS + 1)
        obs_high = torch.full((NUM_BEAMS + 1,), MAX_RANGE)
        obs_low[-1], obs_high[-1] = -math.pi, math.pi
        obs_low, obs_high = obs_low.to(dt), obs_high.to(dt)
        self.observation_spec = Composite(
            lidar=Bounded(0.0, MAX_RANGE, (*bs, NUM_BEAMS), dev, dt),
            goal_heading=Bounded(
                obs_low[-1:].expand(*bs, 1), obs_high[-1:].expand(*bs, 1), (*bs, 1), dev, dt
            ),
            observation=Bounded(
                obs_low.expand(*bs, -1), obs_high.expand(*bs, -1), (*bs, NUM_BEAMS + 1), dev, dt
            ),
            **self._episode_specs(),
            shape=bs,
            device=dev,
        )
        self.action_spec = Categorical(len(ACTIONS), bs, dev, torch.int64)
        self._set_reward_and_done_specs(dt)

    # ----------------------------------------------------------------- public state
    @property
    def dtype(self) -> torch.dtype:
        """The dtype of the floating-point entries (``dtype=`` of the constructor)."""
        return self._dtype

    @property
    def position(self) -> torch.Tensor:
        """``[B, 2]`` int64: each robot's ``(row, col)``."""
        return self._cell_pos[self._s.cell]

    # ----------------------------------------------------------------- dynamics
    def _observe(self) -> dict[str, torch.Tensor]:
        pos = self._cell_pos.index_select(0, self._s.cell)
        if self._obs_table is not None:
            obs = self._obs_table.index_select(0, self._s.cell)
            lidar, heading = obs[:, :NUM_BEAMS], obs[:, NUM_BEAMS:]
        else:
            h, w = self.canvas_shape
            base = self._s.map_idx * (h * w)
            lidar = _trace(self._canvas_flat, base, pos, (h, w), self._beams)
            heading = _heading(pos, self._s.goal)
            if self._dtype is not torch.float32:
                lidar, heading = lidar.to(self._dtype), heading.to(self._dtype)
            obs = torch.cat([lidar, heading], dim=-1)
        return {
            "lidar": lidar,
            "goal_heading": heading,
            "observation": obs,
            "position": pos,
            "goal": self._s.goal,
            "obstacle_length": self._s.length,
            "cul_de_sac": self._s.cul,
            "step_count": self._s.step_count,
        }

    def _assign(self, mask: torch.Tensor) -> None:
        """Start a new episode, on a newly drawn map, in every env where ``mask`` [B] is True."""
        _, idx = self._draw(mask)
        self._s.cell = torch.where(mask, self._start_cells[idx], self._s.cell)

    def _check_action(self, action: torch.Tensor | None) -> None:
        if not isinstance(action, torch.Tensor):
            raise ValueError(
                f"'action' must be an int64 tensor of shape {list(self.batch_size)}, got "
                f"{type(action).__name__}"
            )
        if action.shape != self.batch_size or action.dtype != torch.int64:
            raise ValueError(
                f"'action' must be an int64 tensor of shape {list(self.batch_size)} with values "
                f"in 0..3, got shape {list(action.shape)} and dtype {action.dtype}"
            )
        if bool((action & ~3).any()):
            raise ValueError(
                "'action' values must be in 0..3 (down, right, up, left), got "
                f"{action[(action & ~3) != 0].unique().tolist()}"
            )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action", None)
        self._check_action(action)
        move = self._s.cell * len(ACTIONS) + action
        reward = self._cell_reward.index_select(0, move).unsqueeze(-1)
        stepping = tensordict.get("_step", None)
        if stepping is None:
            self._s.cell = self._next_cell.index_select(0, move)
            self._s.step_count = self._s.step_count + 1
        else:
            stepping = stepping.reshape(self.batch_size)
            self._s.cell = torch.where(stepping, self._next_cell[move], self._s.cell)
            self._s.step_count = self._s.step_count + stepping.unsqueeze(-1)
            reward = reward * stepping.unsqueeze(-1)
        return self._step_result(reward, reward != 0)


_CANONICAL_LIDAR: dict[MapSpec, np.ndarray] = {}


def _canonical_lidars(specs: Sequence[MapSpec]) -> None:
    """Trace the lidar at every free cell of the canonical maps ``specs`` into the cache.

    A reading depends only on the cells within ``MAX_RANGE`` of the robot, i.e. on the
    ``(2R + 1) x (2R + 1)`` window around it (``R = ceil(MAX_RANGE)``, outside the map =
    occupied). The free cells of all maps share few distinct windows (a long corridor
    looks the same all along its middle), so each distinct window is traced once.
    """
    todo = [s for s in dict.fromkeys(specs) if s not in _CANONICAL_LIDAR]
    if not todo:
        return
    r = math.ceil(MAX_RANGE)
    side = 2 * r + 1
    grids, frees, windows = [], [], []
    for spec in todo:
        grid = spec.build_canonical()[0]
        padded = np.pad(grid, r, constant_values=True)
        free = np.argwhere(~grid)
        win = np.lib.stride_tricks.sliding_window_view(padded, (side, side))
        grids.append(grid)
        frees.append(free)
        windows.append(win[free[:, 0], free[:, 1]].reshape(len(free), -1))
    packed = np.ascontiguousarray(np.packbits(np.concatenate(windows), axis=1))
    keys, inverse = np.unique(packed.view(f"V{packed.shape[1]}").ravel(), return_inverse=True)
    unique = np.unpackbits(keys.view(np.uint8).reshape(len(keys), -1), axis=1)
    unique = unique[:, : side * side].astype(np.bool_).reshape(-1, side, side)
    centre = torch.full((len(unique), 2), r, dtype=torch.int64)
    traced = lidar_scan(torch.as_tensor(unique), centre).numpy()
    start = 0
    for spec, grid, free in zip(todo, grids, frees):
        out = np.zeros((*grid.shape, NUM_BEAMS), dtype=np.float32)
        out[free[:, 0], free[:, 1]] = traced[inverse.reshape(-1)[start : start + len(free)]]
        out.flags.writeable = False
        _CANONICAL_LIDAR[spec] = out
        start += len(free)


def _map_lidar(spec: MapSpec) -> np.ndarray:
    """``[H * W, 144]`` float32 lidar at every cell of the built map (zero at walls).

    The map is the canonical one turned ``q = orientation / 90`` times counter-clockwise as
    displayed; each world direction turns with it, by -90° per turn in the lidar's angle
    convention, so beam ``k`` of the turned map is beam ``k + 36 q`` of the canonical one.
    The beam table is exactly quarter-turn symmetric, so this equals tracing the turned map.
    """
    q = spec.orientation // 90
    canonical_spec = dataclasses.replace(spec, orientation=0)
    _canonical_lidars([canonical_spec])
    canonical = _CANONICAL_LIDAR[canonical_spec]
    turned = np.roll(np.rot90(canonical, q, axes=(0, 1)), -q * (NUM_BEAMS // 4), axis=-1)
    return np.ascontiguousarray(turned).reshape(-1, NUM_BEAMS)


class _GridState(_State):
    """The map-set state plus ``cell`` [B], the global cell id of each robot."""

    __slots__ = ("cell",)


def _heading(pos: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """``[N, 1]`` float32 goal heading ``atan2(y - y_g, x - x_g)`` (row is y, col is x)."""
    d = (pos - goal).to(torch.float32)
    return torch.atan2(d[:, :1], d[:, 1:])


def _transitions(
    grid: np.ndarray, goal: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dynamics of one ``[H, W]`` map, per cell id ``r * W + c``.

    Returns ``(position [H*W, 2] int64, next_id [H*W*4] int64, reward [H*W*4] float32)``
    where entry ``id * 4 + a`` is the cell id after action ``a`` and its reward: a move
    into a wall (or off the map) leaves the robot in place with reward -1; a move onto
    the goal gives +1.
    """
    h, w = grid.shape
    rows, cols = np.divmod(np.arange(h * w, dtype=np.int64), w)
    moves = np.asarray(ACTIONS, dtype=np.int64)
    tr = rows[:, None] + moves[None, :, 0]
    tc = cols[:, None] + moves[None, :, 1]
    inside = (tr >= 0) & (tr < h) & (tc >= 0) & (tc < w)
    target = np.clip(tr, 0, h - 1) * w + np.clip(tc, 0, w - 1)
    blocked = ~inside | grid.reshape(-1)[target]
    nxt = np.where(blocked, np.arange(h * w)[:, None], target)
    reward = np.where(blocked, -1.0, 0.0)
    reward[~blocked & (target == goal[0] * w + goal[1])] = 1.0
    return np.stack([rows, cols], -1), nxt.reshape(-1), reward.astype(np.float32).reshape(-1)
