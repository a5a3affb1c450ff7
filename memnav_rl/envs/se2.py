"""Velocity-actuated navigation in SE(2) on the paper's U-obstacle maps (beyond §VII).

The paper's closing line names its next step: "robot systems with higher state, control,
and measurement dimensions such as velocity-actuated ground robots in SE(2)".
:class:`SE2NavEnv` is that robot on the same :class:`~memnav_rl.envs.maps.MapSpec` maps:

- Pose ``(x, y, θ)`` in metres and radians, one cell = 1 m; cell ``(row, col)`` spans
  ``x ∈ [col, col + 1]``, ``y ∈ [row, row + 1]``, its centre at ``(col + 0.5, row + 0.5)``;
  ``θ`` is measured from +x toward +y, as the grid env's angles (DESIGN.md, Coordinates).
- Motion: the unicycle ``ẋ = v cos θ``, ``ẏ = v sin θ``, ``θ̇ = ω``, with ``(v, ω)`` held
  over one step of ``dt`` seconds and integrated exactly along the arc
  (:func:`unicycle_step`).
- Collision: a disc of radius ``robot_radius`` against the occupied cells (squares), with
  the exact disc–square test (:func:`disc_collides`) at evenly spaced points of the arc.
- Lidar: ``num_beams`` beams, beam ``k`` at ``θ + k · 360° / num_beams`` (egocentric),
  ``max_range`` metres, exact ray casting from the continuous pose
  (:func:`se2_lidar_scan`).
- Goal: its distance and bearing in the robot's frame; success within ``goal_radius``.

Everything is batched in torch ops over the ``B`` environments.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite

from memnav_rl._checks import _int_at_least, _positive_float
from memnav_rl.envs._mapset import _MapSetEnv, _State
from memnav_rl.envs.lidar import MAX_RANGE, NUM_BEAMS
from memnav_rl.envs.maps import MapSpec

__all__ = [
    "DEFAULT_PRIMITIVES",
    "SE2_ACTIONS",
    "SE2NavEnv",
    "disc_collides",
    "se2_lidar_scan",
    "unicycle_step",
]

#: The motion primitives of ``action="primitives"`` as fractions ``(v / v_max, ω / ω_max)``:
#: straight, gentle arcs either way, tight arcs either way, turns in place either way.
DEFAULT_PRIMITIVES: tuple[tuple[float, float], ...] = (
    (1.0, 0.0),
    (1.0, 0.5),
    (1.0, -0.5),
    (0.5, 1.0),
    (0.5, -1.0),
    (0.0, 1.0),
    (0.0, -1.0),
)
#: Accepted values of ``SE2NavEnv(action=...)``.
SE2_ACTIONS: tuple[str, ...] = ("continuous", "primitives")

_START_HEADINGS = ("goal", "random")
_OBS_EXTRA = 2  # goal distance, goal bearing


# --------------------------------------------------------------------------- kinematics
def unicycle_step(
    pose: torch.Tensor, v: torch.Tensor, omega: torch.Tensor, dt: float | torch.Tensor
) -> torch.Tensor:
    """Exact unicycle motion over ``dt`` with ``(v, ω)`` held constant.

    The robot moves along an arc of length ``v·dt`` turning by ``φ = ω·dt``; its
    displacement is the arc's chord, of length ``v·dt·sin(φ/2)/(φ/2)``, in direction
    ``θ + φ/2``. Written with ``sinc`` this is the closed form
    ``x' = x + (v/ω)(sin(θ + φ) − sin θ)``, ``y' = y − (v/ω)(cos(θ + φ) − cos θ)`` without its
    ``0/0`` at ``ω = 0``: it is smooth in ``ω`` and gives the straight line there.

    Args:
        pose: ``[..., 3]`` ``(x, y, θ)`` in metres, radians.
        v: ``[...]`` linear velocity in m/s.
        omega: ``[...]`` angular velocity in rad/s.
        dt: step duration in seconds (a float, or a tensor broadcasting with ``v``).

    Returns:
        ``[..., 3]`` the pose after ``dt``, ``θ`` wrapped to ``[-π, π)``.

    >>> p = unicycle_step(torch.tensor([[0.0, 0.0, 0.0]]), torch.tensor([1.0]),
    ...                   torch.tensor([math.pi / 2]), 1.0)          # a quarter circle
    >>> [round(u, 4) for u in p[0].tolist()]   # radius 2/π: ends at (2/π, 2/π) facing +y
    [0.6366, 0.6366, 1.5708]
    """
    phi = omega * dt
    chord = v * dt * torch.sinc(phi / (2 * math.pi))  # torch.sinc(u) = sin(πu)/(πu)
    mid = pose[..., 2] + 0.5 * phi
    x = pose[..., 0] + chord * torch.cos(mid)
    y = pose[..., 1] + chord * torch.sin(mid)
    theta = _wrap(pose[..., 2] + phi)
    return torch.stack([x, y, theta], dim=-1)


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    """Angles wrapped to ``[-π, π)``."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


# --------------------------------------------------------------------------- collision
def _disc_hits(
    occupied: torch.Tensor, base: torch.Tensor, xy: torch.Tensor, width: int, pad: int,
    radius: float,
) -> torch.Tensor:
    """``[N, S]`` bool: the disc at ``xy`` ``[N, S, 2]`` overlaps an occupied cell.

    ``occupied`` is the flat padded canvas (``pad`` wall cells on every side, row width
    ``width``), robot ``n``'s map starting at ``base[n]``. Only the 3 x 3 cells around the
    centre's cell can be within ``radius < 1`` of it; the distance to cell ``(r + i, c + j)``,
    ``i, j ∈ {-1, 0, 1}``, is ``hypot(e_x[j], e_y[i])`` with ``e = (f, 0, 1 − f)`` and ``f``
    the centre's offset in its cell.
    """
    # layout [3, 3, S, N]: the 9 cells outermost, the robots innermost (long vector loops)
    pts = xy.permute(2, 1, 0)  # [2, S, N]
    cell = torch.floor(pts)
    frac = pts - cell
    e = torch.stack([frac, torch.zeros_like(frac), 1.0 - frac]).square_()  # [3, 2, S, N]
    near = (e[:, None, 1] + e[None, :, 0]) < radius * radius  # [3 (row), 3 (col), S, N]
    ci = cell.to(torch.int64)
    centre = base + (ci[1] + pad) * width + ci[0] + pad  # [S, N]
    offsets = torch.arange(-1, 2, device=xy.device)
    shift = (offsets[:, None] * width + offsets[None, :])[..., None, None]  # [3, 3, 1, 1]
    hits = occupied[centre + shift] & near
    return hits.flatten(0, 1).any(0).T  # [N, S]


def disc_collides(grid: torch.Tensor, xy: torch.Tensor, radius: float) -> torch.Tensor:
    """Whether a disc of ``radius`` metres centred at ``xy`` overlaps an occupied cell.

    Exact disc–square test: the disc overlaps the square ``[c, c + 1] x [r, r + 1]`` when the
    square's closest point to the centre is nearer than ``radius`` (touching is no
    overlap). Cells outside the grid count as occupied.

    Args:
        grid: ``[B, H, W]`` bool, ``True`` = occupied.
        xy: ``[B, 2]`` or ``[B, S, 2]`` float centres ``(x, y)`` in metres, inside the grid.
        radius: disc radius in metres, in ``(0, 1)``.

    Returns:
        ``[B]`` or ``[B, S]`` bool.

    >>> grid = torch.zeros(1, 3, 3, dtype=torch.bool)
    >>> grid[0, 1, 2] = True                        # the cell x in [2, 3], y in [1, 2]
    >>> disc_collides(grid, torch.tensor([[[1.74, 1.5], [1.76, 1.5]]]), 0.25).tolist()
    [[False, True]]
    """
    if grid.ndim != 3 or grid.dtype != torch.bool:
        raise ValueError(f"grid must be a [B, H, W] bool tensor, got {tuple(grid.shape)} {grid.dtype}")
    if not (isinstance(radius, (int, float)) and 0 < radius < 1):
        raise ValueError(f"radius must be a number in (0, 1) metres, got {radius!r}")
    squeeze = xy.ndim == 2
    pts = xy[:, None] if squeeze else xy
    if pts.ndim != 3 or pts.shape[0] != grid.shape[0] or pts.shape[-1] != 2:
        raise ValueError(
            f"xy must be [B, 2] or [B, S, 2] with B = {grid.shape[0]}, got {tuple(xy.shape)}"
        )
    b, h, w = grid.shape
    padded = torch.nn.functional.pad(grid, (1, 1, 1, 1), value=True)
    base = torch.arange(b, device=grid.device) * (h + 2) * (w + 2)
    hits = _disc_hits(padded.reshape(-1), base, pts.to(torch.float64), w + 2, 1, float(radius))
    return hits[:, 0] if squeeze else hits


# --------------------------------------------------------------------------- lidar
def _crossings(max_range: float) -> int:
    """Most grid lines of one family a ray can cross at a distance ``< max_range``: the
    ``j``-th (from 0) is at ``(g + j) / |d| >= j``, so ``j < max_range``."""
    return math.ceil(max_range)


def _cast_axis(
    occupied: torch.Tensor, origin: torch.Tensor, step: torch.Tensor, cross: torch.Tensor,
    cross_step: torch.Tensor, lines: torch.Tensor, stride: torch.Tensor, max_range: float,
) -> torch.Tensor:
    """Nearest occupied cell the rays enter across the grid lines of one family.

    For the vertical lines (``x`` integer) a ray from ``(x0, y0)`` with direction ``(dx, dy)``
    crosses its ``j``-th line at ``t_j = (g + j) / |dx|`` (``g`` the distance, in x, from
    ``x0`` to the first line ahead) and enters the cell of column ``floor(x0) + s_x (j + 1)``
    whose row contains ``y0 + t_j·dy``, the row just below ``y`` if the ray moves toward
    −y (``s = sign``): in the coordinate ``u = s_y·y`` that row is ``s_y·floor(u) + (s_y − 1)/2``.
    The same code, with the roles of ``x`` and ``y`` swapped, serves the horizontal lines.

    Args (``N`` rays = robots x beams, ``J`` lines):
        occupied: flat padded canvas, float32: 0 at occupied cells, ``max_range`` at free
            ones (every index the rays reach lies inside it).
        origin: ``[N]`` ``g / |dx|``, the distance to the first line.
        step: ``[N]`` ``1 / |dx|``, the distance between lines.
        cross: ``[N]`` ``s_y·y0 + Q`` (``Q`` keeps ``u`` positive so truncation is floor).
        cross_step: ``[N]`` ``|dy|``.
        lines: ``[J, N]`` int32 flat index of each entered cell, less its ``u`` term (the
            rays run along the inner dimension, so every pass is a long vectorised loop).
        stride: ``[N]`` int32 flat stride of one step of ``floor(u)`` (``s_y`` times the
            row width for vertical lines, ``s_x`` for horizontal ones).
        max_range: range in metres.

    Returns:
        ``[N]`` distance to the first occupied cell entered across these lines, or
        ``max_range``.
    """
    j = torch.arange(lines.shape[0], dtype=origin.dtype, device=origin.device)
    t = torch.addcmul(origin, j[:, None], step).clamp_max_(max_range)
    u = torch.addcmul(cross, t, cross_step).to(torch.int32)
    flat = u.mul_(stride).add_(lines)
    # ``far`` is 0 at occupied cells and max_range at free ones, and t <= max_range: the
    # larger of the two is t where the cell is occupied, max_range where it is free
    far = occupied.index_select(0, flat.reshape(-1)).view_as(t)
    return torch.maximum(t, far).amin(dim=0)


def _cast(
    far: torch.Tensor,
    base: torch.Tensor,
    pose: torch.Tensor,
    padded_shape: tuple[int, int],
    pad: int,
    beam_offsets: torch.Tensor,
    max_range: float,
) -> torch.Tensor:
    """Readings ``[B, K]`` of robots at ``pose`` ``[B, 3]`` on flat padded canvases.

    ``far`` holds each robot's ``(H + 2 pad) x (W + 2 pad)`` canvas (``pad`` wall cells on
    every side, ``pad >= ceil(max_range) + 2``) as float32, 0 at occupied cells and
    ``max_range`` at free ones, robot ``b``'s starting at ``base[b]``.
    """
    hp, wp = padded_shape
    b = pose.shape[0]
    k = beam_offsets.shape[0]
    p = pose.to(torch.float32)
    ang = p[:, 2:3] + beam_offsets  # [B, K]
    dx, dy = torch.cos(ang), torch.sin(ang)
    x0, y0 = p[:, 0:1], p[:, 1:2]
    cx, cy = torch.floor(x0), torch.floor(y0)
    fx, fy = x0 - cx, y0 - cy
    pos_x, pos_y = dx >= 0, dy >= 0
    sx = torch.where(pos_x, 1, -1).to(torch.int32)
    sy = torch.where(pos_y, 1, -1).to(torch.int32)
    adx, ady = dx.abs().clamp_min(1e-12), dy.abs().clamp_min(1e-12)
    inv_x, inv_y = 1.0 / adx, 1.0 / ady
    gap_x = torch.where(pos_x, 1.0 - fx, fx) * inv_x
    gap_y = torch.where(pos_y, 1.0 - fy, fy) * inv_y
    q = float(max(hp, wp))
    # u = s·coordinate + Q, so that int truncation is floor; cell row/col = s·(u − Q) + (s − 1)/2
    ux = torch.where(pos_y, y0, -y0) + q  # the row coordinate met at vertical lines
    uy = torch.where(pos_x, x0, -x0) + q  # the column coordinate met at horizontal lines
    base_k = base.to(torch.int32)[:, None]  # [B, 1]
    cxi = (cx.to(torch.int32) + pad)  # padded column of the robot's cell
    cyi = (cy.to(torch.int32) + pad)
    n_lines = _crossings(max_range)
    jj = torch.arange(1, n_lines + 1, dtype=torch.int32, device=pose.device)
    qi = int(q)
    # the per-ray constants first ([B, K]), then one product and one sum over [B, K, J]
    # vertical lines: column cx + s_x (j + 1); row = s_y (u − Q) + (s_y − 1)/2 + pad
    row_const = torch.where(pos_y, (pad - qi) * wp, (pad + qi - 1) * wp).to(torch.int32)
    lines_v = (jj[:, None] * sx.reshape(1, -1)).add_((base_k + row_const + cxi).reshape(1, -1))
    # horizontal lines: row cy + s_y (j + 1); column = s_x (u − Q) + (s_x − 1)/2 + pad
    col_const = torch.where(pos_x, pad - qi, pad + qi - 1).to(torch.int32)
    lines_h = (jj[:, None] * (sy * wp).reshape(1, -1)).add_(
        (base_k + col_const + cyi * wp).reshape(1, -1)
    )
    n = b * k
    d_v = _cast_axis(
        far, gap_x.reshape(n), inv_x.reshape(n), ux.reshape(n), ady.reshape(n),
        lines_v, (sy * wp).reshape(n), max_range,
    )
    d_h = _cast_axis(
        far, gap_y.reshape(n), inv_y.reshape(n), uy.reshape(n), adx.reshape(n),
        lines_h, sx.reshape(n), max_range,
    )
    return torch.minimum(d_v, d_h).view(b, k)


def _beam_offsets(num_beams: int, device: torch.device | str | None = None) -> torch.Tensor:
    return (torch.arange(num_beams, dtype=torch.float64) * (2 * math.pi / num_beams)).to(
        device=device, dtype=torch.float32
    )


def se2_lidar_scan(
    grid: torch.Tensor,
    pose: torch.Tensor,
    num_beams: int = NUM_BEAMS,
    max_range: float = MAX_RANGE,
) -> torch.Tensor:
    """Egocentric lidar readings of robots at continuous poses, by exact ray casting.

    Beam ``k`` leaves ``(x, y)`` in direction ``θ + k · 360° / num_beams`` and returns the
    distance at which it first enters an occupied cell (outside the grid = occupied), or
    ``max_range`` when it enters none closer. The entry distances are the ray's crossings
    of the grid lines (the cells of a DDA traversal), all computed at once: a ray of
    length ``R`` crosses at most ``ceil(R)`` vertical and as many horizontal lines.
    A ray through an exact lattice corner enters the diagonal cell there (it only
    touches the two edge neighbours). Computed in float32.

    Args:
        grid: ``[B, H, W]`` bool, ``True`` = occupied.
        pose: ``[B, 3]`` ``(x, y, θ)``, ``(x, y)`` inside the grid.
        num_beams: beams over 360°.
        max_range: range in metres.

    Returns:
        ``[B, num_beams]`` float32 metres in ``[0, max_range]``.

    >>> grid = torch.zeros(1, 5, 5, dtype=torch.bool)
    >>> grid[0, 2, 4] = True                        # x in [4, 5], y in [2, 3]
    >>> z = se2_lidar_scan(grid, torch.tensor([[2.5, 2.5, 0.0]]))
    >>> z[0, 0].item(), z[0, 36].item()             # ahead: 1.5 m; at +90° (+y): 2.5 m
    (1.5, 2.5)
    >>> round(se2_lidar_scan(grid, torch.tensor([[2.5, 2.5, math.pi / 2]]))[0, 108].item(), 4)
    1.5
    """
    if grid.ndim != 3 or grid.dtype != torch.bool:
        raise ValueError(f"grid must be a [B, H, W] bool tensor, got {tuple(grid.shape)} {grid.dtype}")
    if pose.shape != (grid.shape[0], 3) or not pose.is_floating_point():
        raise ValueError(
            f"pose must be a [B, 3] = [{grid.shape[0]}, 3] float tensor, got "
            f"{tuple(pose.shape)} {pose.dtype}"
        )
    _int_at_least("num_beams", num_beams)
    _positive_float("max_range", max_range)
    b, h, w = grid.shape
    pad = _crossings(max_range) + 2
    padded = torch.nn.functional.pad(grid, (pad, pad, pad, pad), value=True)
    hp, wp = h + 2 * pad, w + 2 * pad
    base = torch.arange(b, device=grid.device) * (hp * wp)
    inside = (pose[:, 0] >= 0) & (pose[:, 0] <= w) & (pose[:, 1] >= 0) & (pose[:, 1] <= h)
    if not bool(inside.all()):
        raise ValueError(
            f"pose (x, y) must lie inside the {h} x {w} grid, got {pose[~inside, :2].tolist()}"
        )
    offsets = _beam_offsets(num_beams, grid.device)
    far = _far_table(padded.reshape(-1), float(max_range))
    return _cast(far, base, pose, (hp, wp), pad, offsets, float(max_range))


def _far_table(occupied: torch.Tensor, max_range: float) -> torch.Tensor:
    """The float32 table :func:`_cast` gathers: 0 at occupied cells, ``max_range`` at free ones."""
    return torch.where(occupied, 0.0, max_range).to(torch.float32)


# --------------------------------------------------------------------------- the env
class SE2NavEnv(_MapSetEnv):
    """Batched unicycle navigation with an egocentric lidar on the U-obstacle maps.

    Every env runs its own :class:`MapSpec` map; all maps sit at the top-left of one
    common canvas ``[H, W]`` (the largest map size), the rest of it wall. An episode starts
    at the centre of the map's start cell, facing the goal along the corridor axis
    (``start_heading="goal"``) or in a direction drawn uniformly (``"random"``).

    Each step holds ``(v, ω)`` for ``dt`` seconds (exact arc, :func:`unicycle_step`). The
    disc of radius ``robot_radius`` is tested against the occupied cells with the exact
    disc–square test at ``n`` evenly spaced points of the arc, its end included
    (``n = ceil(v_max·dt / collision_spacing)``). A collision gives reward −1, terminates
    the episode and leaves the robot at the pose it started the step from. Otherwise,
    ending the step within ``goal_radius`` of the goal cell's centre gives +1 and
    terminates; every other step gives 0. An episode reaching ``max_steps`` steps without
    terminating is truncated.

    Args:
        maps: a list of :class:`MapSpec` or a map-set name (seed 0).
        batch_size: ``[B]``.
        max_steps: step limit per episode (an int, or one per env).
        device: torch device (CPU by default).
        seed: seed of the env's generator (maps drawn, random headings).
        sampling: ``"random"`` (maps drawn uniformly) or ``"cycle"`` (env ``i`` runs
            ``maps[(i + k B) % len(maps)]`` at its ``k``-th reset), as in ``GridNavEnv``.
        action: ``"continuous"`` — ``"action"`` ``[B, 2]`` float32 ``(v, ω)``, a
            ``Bounded`` spec ``[0, v_max] x [−ω_max, ω_max]`` — or ``"primitives"`` —
            ``"action"`` ``[B]`` int64 index into ``primitives``, a ``Categorical`` spec.
        primitives: the ``(v, ω)`` pairs (m/s, rad/s) of ``action="primitives"``, each
            within the bounds; default :data:`DEFAULT_PRIMITIVES` scaled by ``v_max``,
            ``w_max``.
        dt: seconds per step.
        v_max: top speed in m/s (``v ∈ [0, v_max]``, no reversing).
        w_max: top turn rate in rad/s (``ω ∈ [−w_max, w_max]``).
        robot_radius: disc radius in metres, in ``(0, 0.5)`` (the corridors are 1 m wide).
        goal_radius: success distance to the goal cell's centre, metres.
        start_heading: ``"goal"`` or ``"random"``.
        collision_spacing: largest distance in metres between two collision tests along
            a step's arc.
        num_beams, max_range: the lidar (144 beams, 5 m as the grid env).

    Specs (``B`` batch, ``K`` beams, ``H x W`` canvas):

    - observation: ``"lidar"`` ``[B, K]`` float32 metres; ``"goal_distance"`` ``[B, 1]``
      metres and ``"goal_bearing"`` ``[B, 1]`` radians in ``[−π, π)`` (the goal's
      direction in the robot frame, counter-clockwise from its heading in the
      ``θ`` sense); ``"observation"`` ``[B, K + 2]``: lidar, distance, bearing;
      ``"goal_heading"`` ``[B, 1]`` the grid env's world-frame ``atan2(y − y_g, x − x_g)``;
      ``"pose"`` ``[B, 3]`` float32 ``(x, y, θ)``; ``"position"`` ``[B, 2]`` int64 the
      ``(row, col)`` cell of the robot's centre; ``"goal"`` ``[B, 2]`` int64 goal cell;
      ``"obstacle_length"``, ``"cul_de_sac"``, ``"step_count"``, ``"is_init"`` as in
      ``GridNavEnv``.
    - action: see ``action``; a wrong shape, dtype, a non-finite or out-of-bounds value
      raises ``ValueError``.
    - reward ``[B, 1]`` float32 in ``{−1, 0, 1}``; ``"done"``, ``"terminated"``,
      ``"truncated"`` ``[B, 1]`` bool.

    Partial resets (``"_reset"``) and steps (``"_step"``) work as in ``GridNavEnv``;
    ``env.set_seed(s)`` makes what follows bit-identical for a given action sequence.
    ``env.grid`` is the ``[B, H, W]`` true map of every env (the expert never reads it).

    >>> from memnav_rl.envs import MapSpec
    >>> env = SE2NavEnv([MapSpec("cul_de_sac", 4, 0)], batch_size=[1], seed=0)
    >>> td = env.reset()
    >>> td["pose"].tolist(), td["goal_distance"].item(), td["observation"].shape
    ([[3.5, 4.5, 0.0]], 10.0, torch.Size([1, 146]))
    >>> td["action"] = torch.tensor([[1.0, 0.0]])   # 1 m/s straight ahead for dt = 0.5 s
    >>> env.step(td)["next", "pose"].tolist()
    [[4.0, 4.5, 0.0]]
    """

    def __init__(
        self,
        maps: Sequence[MapSpec] | str,
        batch_size: Sequence[int] | torch.Size = (1,),
        max_steps: int | Sequence[int] = 400,
        device: torch.device | str | None = None,
        seed: int | None = None,
        sampling: str = "random",
        action: str = "continuous",
        primitives: Sequence[Sequence[float]] | None = None,
        dt: float = 0.5,
        v_max: float = 1.0,
        w_max: float = math.pi / 2,
        robot_radius: float = 0.25,
        goal_radius: float = 0.5,
        start_heading: str = "goal",
        collision_spacing: float = 0.05,
        num_beams: int = NUM_BEAMS,
        max_range: float = MAX_RANGE,
    ) -> None:
        if action not in SE2_ACTIONS:
            raise ValueError(f"action must be one of {SE2_ACTIONS}, got {action!r}")
        if start_heading not in _START_HEADINGS:
            raise ValueError(f"start_heading must be one of {_START_HEADINGS}, got {start_heading!r}")
        self.dt = _positive_float("dt", dt)
        self.v_max = _positive_float("v_max", v_max)
        self.w_max = _positive_float("w_max", w_max)
        self.goal_radius = _positive_float("goal_radius", goal_radius)
        self.robot_radius = _positive_float("robot_radius", robot_radius)
        if self.robot_radius >= 0.5:
            raise ValueError(
                f"robot_radius must be in (0, 0.5) metres so the robot fits the 1-m corridors, "
                f"got {robot_radius!r}"
            )
        spacing = _positive_float("collision_spacing", collision_spacing)
        self.num_beams = _int_at_least("num_beams", num_beams)
        self.max_range = _positive_float("max_range", max_range)
        self.action_mode = action
        self.start_heading = start_heading
        self.primitives = self._as_primitives(primitives)
        self.collision_substeps = max(1, math.ceil(self.v_max * self.dt / spacing - 1e-9))
        super().__init__(maps, batch_size, max_steps, device, seed, sampling)
        self._build_static()
        self._make_specs()
        state = _SE2State()
        state.pose = torch.zeros(self.batch_size[0], 3, dtype=torch.float64, device=self.device)
        state.lidar = None
        self._start(seed, state)

    # ----------------------------------------------------------------- construction
    def _as_primitives(self, primitives: Sequence[Sequence[float]] | None) -> torch.Tensor:
        if primitives is None:
            table = [(f_v * self.v_max, f_w * self.w_max) for f_v, f_w in DEFAULT_PRIMITIVES]
        else:
            try:
                table = [(float(v), float(w)) for v, w in primitives]
            except (TypeError, ValueError):
                raise ValueError(
                    f"primitives must be a sequence of (v, omega) pairs, got {primitives!r}"
                ) from None
        tol = 1e-9
        bad = [
            (v, w) for v, w in table
            if not (-tol <= v <= self.v_max + tol and abs(w) <= self.w_max + tol)
        ]
        if not table or bad:
            raise ValueError(
                f"primitives must be a non-empty sequence of (v, omega) with v in [0, "
                f"{self.v_max}] and |omega| <= {self.w_max}, got {table!r}"
            )
        return torch.tensor(table, dtype=torch.float32)

    def _build_static(self) -> None:
        built, canvases = self._build_canvas()
        h, w = self.canvas_shape
        pad = _crossings(self.max_range) + 2
        self._pad = pad
        self._padded_shape = (h + 2 * pad, w + 2 * pad)
        dev = self.device
        padded = np.pad(canvases, ((0, 0), (pad, pad), (pad, pad)), constant_values=True)
        self._occupied = torch.as_tensor(padded, device=dev).reshape(-1)
        self._far = _far_table(self._occupied, self.max_range)
        self._map_base = torch.arange(len(built), device=dev) * (padded.shape[1] * padded.shape[2])
        start = np.array([s for _, s, _ in built], dtype=np.float64)
        goal = np.array([g for _, _, g in built], dtype=np.int64)
        self._start_xy = torch.as_tensor(start[:, ::-1] + 0.5, device=dev)
        self._goal_xy = torch.as_tensor(goal[:, ::-1] + 0.5, dtype=torch.float64, device=dev)
        axis = goal[:, ::-1] + 0.5 - (start[:, ::-1] + 0.5)
        self._start_theta = torch.as_tensor(np.arctan2(axis[:, 1], axis[:, 0]), device=dev)
        self._beam_offsets = _beam_offsets(self.num_beams, dev)
        self._fractions = torch.arange(
            1, self.collision_substeps + 1, dtype=torch.float64, device=dev
        ) / self.collision_substeps
        self._primitives = self.primitives.to(dev)

    def _make_specs(self) -> None:
        bs, dev = self.batch_size, self.device
        h, w = self.canvas_shape
        k = self.num_beams
        pi = math.pi
        obs_low = torch.zeros(k + _OBS_EXTRA)
        obs_high = torch.full((k + _OBS_EXTRA,), self.max_range)
        obs_high[k] = math.hypot(h, w)
        obs_low[k + 1], obs_high[k + 1] = -pi, pi
        self.observation_spec = Composite(
            lidar=Bounded(0.0, self.max_range, (*bs, k), dev, torch.float32),
            goal_distance=Bounded(0.0, math.hypot(h, w), (*bs, 1), dev, torch.float32),
            goal_bearing=Bounded(-pi, pi, (*bs, 1), dev, torch.float32),
            goal_heading=Bounded(-pi, pi, (*bs, 1), dev, torch.float32),
            observation=Bounded(
                obs_low.expand(*bs, -1), obs_high.expand(*bs, -1), (*bs, k + _OBS_EXTRA), dev,
                torch.float32,
            ),
            pose=Bounded(
                torch.tensor([0.0, 0.0, -pi]).expand(*bs, 3),
                torch.tensor([float(w), float(h), pi]).expand(*bs, 3), (*bs, 3), dev,
                torch.float32,
            ),
            **self._episode_specs(),
            shape=bs,
            device=dev,
        )
        if self.action_mode == "continuous":
            low = torch.tensor([0.0, -self.w_max]).expand(*bs, 2)
            high = torch.tensor([self.v_max, self.w_max]).expand(*bs, 2)
            self.action_spec = Bounded(low, high, (*bs, 2), dev, torch.float32)
        else:
            self.action_spec = Categorical(len(self.primitives), bs, dev, torch.int64)
        self._set_reward_and_done_specs(torch.float32)

    # ----------------------------------------------------------------- public state
    @property
    def pose(self) -> torch.Tensor:
        """``[B, 3]`` float64 ``(x, y, θ)`` of each robot (the env's own precision)."""
        return self._s.pose.clone()

    # ----------------------------------------------------------------- dynamics
    def _scan(self, rows: torch.Tensor | None = None) -> torch.Tensor:
        """``[B, K]`` lidar at the current poses; with ``rows`` (env indices) only those envs
        are traced, the others keep their last reading (their pose has not changed)."""
        s = self._s
        if rows is None or s.lidar is None:
            base = self._map_base.index_select(0, s.map_idx)
            lidar = _cast(self._far, base, s.pose, self._padded_shape, self._pad,
                          self._beam_offsets, self.max_range)
        else:
            lidar = s.lidar.clone()  # the last reading went out in a tensordict
            if rows.numel():
                base = self._map_base.index_select(0, s.map_idx.index_select(0, rows))
                traced = _cast(self._far, base, s.pose.index_select(0, rows),
                               self._padded_shape, self._pad, self._beam_offsets, self.max_range)
                lidar.index_copy_(0, rows, traced)
        s.lidar = lidar
        return lidar

    def _observe(self, rows: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        s = self._s
        pose = s.pose
        lidar = self._scan(rows)
        delta = s.goal_xy - pose[:, :2]
        dist = torch.linalg.vector_norm(delta, dim=-1, keepdim=True)
        bearing = _wrap(torch.atan2(delta[:, 1:], delta[:, :1]) - pose[:, 2:])
        away = pose[:, :2] - s.goal_xy  # the grid env's atan2(y - y_g, x - x_g)
        heading = torch.atan2(away[:, 1:], away[:, :1])
        dist32, bearing32 = dist.float(), bearing.float()
        pose32 = pose.float()
        cell = torch.floor(pose[:, [1, 0]]).to(torch.int64)
        return {
            "lidar": lidar,
            "goal_distance": dist32,
            "goal_bearing": bearing32,
            "goal_heading": heading.float(),
            "observation": torch.cat([lidar, dist32, bearing32], dim=-1),
            "pose": pose32,
            "position": cell,
            "goal": s.goal,
            "obstacle_length": s.length,
            "cul_de_sac": s.cul,
            "step_count": s.step_count,
        }

    def _assign(self, mask: torch.Tensor) -> None:
        """New episode, on a newly drawn map, in every env where ``mask`` [B] is True."""
        n_env = self.batch_size[0]
        drawn, idx = self._draw(mask)  # the maps first: the heading draw follows it
        if self.start_heading == "random":
            theta = torch.rand(n_env, generator=self._gen, device=self.device, dtype=torch.float64)
            theta = theta * (2 * math.pi) - math.pi
        else:
            theta = self._start_theta[drawn]
        s = self._s
        start = torch.cat([self._start_xy[drawn], theta[:, None]], dim=-1)
        s.pose = torch.where(mask[:, None], start, s.pose)
        s.goal_xy = self._goal_xy[idx]

    def _observe_after_reset(self, mask: torch.Tensor, partial: bool) -> dict[str, torch.Tensor]:
        # a partial reset traces the lidar only where the robots moved
        return self._observe(torch.nonzero(mask).squeeze(-1) if partial else None)

    def _velocities(self, action: object) -> torch.Tensor:
        """``[B, 2]`` float64 ``(v, ω)`` from a validated ``"action"``."""
        bs = list(self.batch_size)
        if not isinstance(action, torch.Tensor):
            raise ValueError(f"'action' must be a tensor, got {type(action).__name__}")
        if self.action_mode == "primitives":
            if action.shape != self.batch_size or action.dtype != torch.int64:
                raise ValueError(
                    f"'action' must be an int64 tensor of shape {bs} (a primitive index in "
                    f"0..{len(self.primitives) - 1}), got shape {list(action.shape)} and dtype "
                    f"{action.dtype}"
                )
            n = len(self.primitives)
            if bool(((action < 0) | (action >= n)).any()):
                bad = action[(action < 0) | (action >= n)].unique().tolist()
                raise ValueError(f"'action' values must be in 0..{n - 1}, got {bad}")
            return self._primitives.index_select(0, action).to(torch.float64)
        if action.shape != (*self.batch_size, 2) or not action.is_floating_point():
            raise ValueError(
                f"'action' must be a float tensor of shape {[*bs, 2]} holding (v, omega), got "
                f"shape {list(action.shape)} and dtype {action.dtype}"
            )
        vw = action.to(torch.float64)
        tol = 1e-6
        v, w = vw[:, 0], vw[:, 1]
        ok = (v >= -tol * self.v_max) & (v <= self.v_max * (1 + tol)) & (w.abs() <= self.w_max * (1 + tol))
        if not bool(ok.all()):
            raise ValueError(
                f"'action' must hold finite (v, omega) with v in [0, {self.v_max}] and |omega| <= "
                f"{self.w_max}, got {action[~ok].tolist()}"
            )
        return torch.stack([v.clamp(0.0, self.v_max), w.clamp(-self.w_max, self.w_max)], dim=-1)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        vw = self._velocities(tensordict.get("action", None))
        st = self._s
        pose = st.pose
        # the arc sampled at fractions s of the step (s = 1 is the end pose)
        s = self._fractions
        phi = vw[:, 1:] * (self.dt * s)  # [B, S]
        chord = vw[:, :1] * (self.dt * s) * torch.sinc(phi / (2 * math.pi))
        mid = pose[:, 2:] + 0.5 * phi
        xy = torch.stack(
            [pose[:, :1] + chord * torch.cos(mid), pose[:, 1:2] + chord * torch.sin(mid)], dim=-1
        )  # [B, S, 2]
        base = self._map_base.index_select(0, st.map_idx)
        w_pad = self._padded_shape[1]
        collided = _disc_hits(self._occupied, base, xy, w_pad, self._pad, self.robot_radius).any(
            -1, keepdim=True
        )
        new_pose = torch.cat([xy[:, -1], _wrap(pose[:, 2:] + phi[:, -1:])], dim=-1)
        stepping = tensordict.get("_step", None)
        moving = ~collided
        if stepping is not None:
            stepping = stepping.reshape(*self.batch_size, 1)
            moving = moving & stepping
            collided = collided & stepping
        st.pose = torch.where(moving, new_pose, pose)
        reached = moving & (
            torch.linalg.vector_norm(st.pose[:, :2] - st.goal_xy, dim=-1, keepdim=True)
            <= self.goal_radius
        )
        st.step_count = st.step_count + (1 if stepping is None else stepping)
        reward = reached.to(torch.float32) - collided.to(torch.float32)
        return self._step_result(reward, reached | collided)


class _SE2State(_State):
    """The map-set state plus ``pose`` [B, 3] float64, the last ``lidar`` [B, K] (``None``
    before the first scan) and the goal centre ``goal_xy`` [B, 2] float64 of each env."""

    __slots__ = ("goal_xy", "lidar", "pose")
