"""The A* expert of the paper (§III) as a TorchRL Transform, and a policy that follows it.

:class:`AStarExpert` is appended to a :class:`~memnav_rl.envs.GridNavEnv`
(``TransformedEnv(GridNavEnv(...), AStarExpert())``). On every reset and every step, for
every env of the batch, it updates that env's occupancy grid from ``"lidar"`` at
``"position"`` and labels the state with the first action of the lexicographically
smallest shortest path to ``"goal"`` on that map (unknown = free), the same label as
:func:`~memnav_rl.experts.astar.astar` on a copy of the map. The label therefore depends
on the history of the trajectory actually driven, whoever drove it: the expert itself,
a learner, a random policy. It never reads the true grid; from the env it takes only the
canvas shape and each map's extent (the bounding box of the workspace).

:class:`ExpertPolicy` copies ``"expert_action"`` to ``"action"``: the env driven by the
expert (evaluation, the A* ratio, the VC data set).
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.data import Binary, Categorical, Composite

from memnav_rl.experts._expert_frame import _CopyLabel, _ExpertTransform
from memnav_rl.experts.planner import IncrementalPlanner
from memnav_rl.experts.wavefront import WavefrontPlanner

__all__ = ["AStarExpert", "ExpertPolicy"]

_PLANNERS = ("auto", "numba", "torch")


class AStarExpert(_ExpertTransform):
    """Occupancy-grid mapping + A* labels on every reset and step (paper §III).

    Reads ``"lidar"`` ``[B, 144]`` (metres), ``"position"`` and ``"goal"`` ``[B, 2]``
    int64 ``(row, col)``; writes

    - ``"expert_action"`` ``[B]`` int64, ``Categorical(4)`` (0 down, 1 right, 2 up, 3 left):
      first action of the lexicographically smallest shortest 4-connected path to the goal
      on the expert's current map (order down < right < up < left);
    - ``"expert_reachable"`` ``[B, 1]`` bool: whether the goal is reachable on that map.
      Where it is not, the label is the fixed
      :data:`~memnav_rl.experts.planner.UNREACHABLE_ACTION` (0), not an invented plan; at
      the goal itself (a terminal state) the label is also 0, with ``True``.

    Each env's map is cleared when that env resets (``"_reset"`` partial resets included)
    and is updated only for the envs that step (``"_step"``). Both keys are registered in
    the observation spec. The parent must be a :class:`~memnav_rl.envs.GridNavEnv` (or
    expose ``canvas_shape``, ``maps`` and ``map_index`` the same way). Work per step
    searches only when a newly seen obstacle blocks the plan.

    Args:
        planner: ``"numba"``: the compiled CPU batch loop of
            :class:`~memnav_rl.experts.planner.IncrementalPlanner` (numpy state; the
            inputs are copied to the host and the labels back); ``"torch"``:
            :class:`~memnav_rl.experts.wavefront.WavefrontPlanner`, batched tensor ops on
            the env's device, nothing of the batch leaves it; ``"auto"`` (default): numba
            when the env is on the CPU, torch on any other device. Both give the same
            labels.

    >>> from torchrl.envs import TransformedEnv
    >>> from memnav_rl.envs import GridNavEnv, MapSpec
    >>> env = TransformedEnv(GridNavEnv([MapSpec("cul_de_sac", 4, 0)], batch_size=[1]),
    ...                      AStarExpert())
    >>> td = env.rollout(40, ExpertPolicy())
    >>> td["action"][0].tolist()   # toward the opening, sees the closed end, goes round
    [1, 1, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 2, 2]
    >>> td["next", "reward"][0, -1].item()
    1.0
    """

    _IN_KEYS = ("lidar", "position", "goal")
    _OUT_KEYS = ("expert_action", "expert_reachable")
    _ENV_ATTRS = ("canvas_shape", "maps", "map_index")
    _ENV_NAME = "a GridNavEnv"

    def __init__(self, planner: str = "auto") -> None:
        if not isinstance(planner, str) or planner not in _PLANNERS:
            raise ValueError(f"planner must be one of {_PLANNERS}, got {planner!r}")
        super().__init__()
        self.planner_kind = planner
        self._planner: IncrementalPlanner | WavefrontPlanner | None = None
        self._shapes: np.ndarray | None = None
        self._shapes_t: torch.Tensor | None = None

    # ------------------------------------------------------------------ specs
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Add ``"expert_action"`` ``Categorical(4)`` ``[B]`` and ``"expert_reachable"``
        ``[B, 1]`` bool to the observation spec."""
        shape = observation_spec.shape
        device = observation_spec.device
        observation_spec["expert_action"] = Categorical(4, shape, device, torch.int64)
        observation_spec["expert_reachable"] = Binary(1, (*shape, 1), device, torch.bool)
        return observation_spec

    # ------------------------------------------------------------------ state
    @property
    def planner(self) -> IncrementalPlanner | WavefrontPlanner:
        """The per-env maps and plans (created on the first reset)."""
        if self._planner is None:
            raise RuntimeError("AStarExpert has no state yet: reset its env first")
        return self._planner

    def planning_grid(self, index: int) -> np.ndarray:
        """Env ``index``'s current map as the expert plans on it: ``[H, W]`` bool over the
        canvas, ``True`` = occupied or outside the env's map; unknown cells are free."""
        grid = self.planner.planning_grid(index)
        return grid.cpu().numpy() if isinstance(grid, torch.Tensor) else grid

    @property
    def occupancy(self) -> torch.Tensor:
        """``[B, H, W]`` uint8 copy of the maps: 0 unknown, 1 free, 2 occupied."""
        occupancy = self.planner.occupancy
        if isinstance(occupancy, torch.Tensor):
            return occupancy.clone()
        return torch.from_numpy(occupancy.copy())

    def _ensure_planner(self, batch_size: int):
        base = self._base_env()
        device = torch.device(base.device if base.device is not None else "cpu")
        kind = self.planner_kind
        if kind == "auto":
            kind = "numba" if device.type == "cpu" else "torch"
        cls = WavefrontPlanner if kind == "torch" else IncrementalPlanner
        if (
            not isinstance(self._planner, cls)
            or self._planner.batch_size != batch_size
            or (cls is WavefrontPlanner and self._planner.device != device)
        ):
            if cls is WavefrontPlanner:
                self._planner = WavefrontPlanner(batch_size, base.canvas_shape, device=device)
            else:
                self._planner = IncrementalPlanner(batch_size, base.canvas_shape)
            self._shapes = np.array([m.shape for m in base.maps], dtype=np.int64)
            self._shapes_t = torch.as_tensor(self._shapes, device=device)
        return base

    # ------------------------------------------------------------------ labelling
    def _label(
        self,
        data: TensorDictBase,
        reset: torch.Tensor | None,
        active: torch.Tensor | None,
        extent: np.ndarray | torch.Tensor | None,
    ) -> TensorDictBase:
        self._check_inputs(data)
        lidar, position, goal = (data.get(k) for k in self._IN_KEYS)
        n = self.planner.batch_size
        if isinstance(self.planner, WavefrontPlanner):  # on the env's device throughout
            action, reachable = self.planner.observe(
                lidar, position, goal if reset is not None else None, extent,
                reset=None if reset is None else reset.reshape(n),
                active=None if active is None else active.reshape(n),
            )
            data.set("expert_action", action.clone())
            data.set("expert_reachable", reachable.unsqueeze(-1).clone())
            return data
        action, reachable = self.planner.observe(
            lidar.detach().cpu().numpy(),
            position.detach().cpu().numpy(),
            goal.detach().cpu().numpy() if reset is not None else None,
            extent,
            reset=None if reset is None else reset.reshape(n).cpu().numpy(),
            active=None if active is None else active.reshape(n).cpu().numpy(),
        )
        device = position.device
        data.set("expert_action", torch.from_numpy(action.copy()).to(device))
        data.set("expert_reachable", torch.from_numpy(reachable.copy()).to(device).unsqueeze(-1))
        return data

    def _label_reset(
        self, tensordict_reset: TensorDictBase, n: int, mask: torch.Tensor | None
    ) -> TensorDictBase:
        base = self._ensure_planner(n)
        if isinstance(self.planner, WavefrontPlanner):
            if mask is None:
                mask = torch.ones(n, dtype=torch.bool, device=self.planner.device)
            shapes = self._shapes_t[base.map_index]
            extent = torch.cat([torch.zeros_like(shapes), shapes], dim=-1)
            return self._label(tensordict_reset, mask, None, extent)
        if mask is None:
            mask = torch.ones(n, dtype=torch.bool)
        extent = np.zeros((n, 4), dtype=np.int64)
        extent[:, 2:] = self._shapes[base.map_index.cpu().numpy()]
        return self._label(tensordict_reset, mask, None, extent)

    def _label_step(
        self, next_tensordict: TensorDictBase, stepping: torch.Tensor | None
    ) -> TensorDictBase:
        return self._label(next_tensordict, None, stepping, None)


class ExpertPolicy(TensorDictModule):
    """Drive by the expert: copy ``"expert_action"`` ``[B]`` int64 to ``"action"``.

    Used with an env carrying :class:`AStarExpert` for evaluation, the A* ratio and the VC
    data set. Where the goal is unreachable on the expert's map it forwards the fixed label
    (``expert_reachable`` tells such states apart).

    >>> from tensordict import TensorDict
    >>> ExpertPolicy()(TensorDict(expert_action=torch.tensor([2, 0]), batch_size=[2]))["action"]
    tensor([2, 0])
    """

    def __init__(self) -> None:
        super().__init__(_CopyLabel(), in_keys=["expert_action"], out_keys=["action"])

