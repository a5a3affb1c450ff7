"""The robot's laser range finder (paper §VI-A): 144 beams over 360°, 5 m range.

Beam ``k`` leaves the centre of the robot's cell (world ``x = col + 0.5``,
``y = row + 0.5``) at angle ``k * 2.5°``, measured from +x toward +y (the world frame; the
robot has no heading). It returns the exact Euclidean distance, in metres, at which the
ray first enters an occupied cell, or :data:`MAX_RANGE` when no occupied cell is entered
closer than that. Cells outside the grid count as occupied.

The robot always sits at a cell centre, so the cells a beam passes through, and the
distances at which it enters them, are the same from every cell. :func:`beam_table`
computes that traversal once, exactly (Amanatides–Woo grid traversal: step to whichever
cell boundary, vertical or horizontal, the ray crosses next), and :func:`lidar_scan` is
a batched gather over it. When the number of beams is a multiple of 4, the beams of one
quadrant are traced and the other three quadrants are their exact quarter turns, so the
scan of a map rotated by 90° is exactly the rotated scan (beams shifted by a quarter of
the beams), bit for bit.

Exact corners. A ray that passes exactly through a lattice corner (with 2.5° steps this
happens only on the diagonals 45°, 135°, 225°, 315°) is taken to *touch* all three cells
that meet the current one at that corner: the two edge neighbours and the diagonal one
are all entered at the corner's distance. So two walls touching only at a corner block
the beam, just as they block the robot, which cannot move diagonally.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import torch

from memnav_rl._checks import _positive_float, _positive_int

__all__ = ["MAX_RANGE", "NUM_BEAMS", "BeamTable", "beam_angles", "beam_table", "lidar_scan"]

#: Number of lidar beams, evenly spaced over 360° (2.5° apart).
NUM_BEAMS: int = 144
#: Maximum range in metres; the reading of a beam that hits nothing.
MAX_RANGE: float = 5.0

_TIE = 1e-9


@dataclasses.dataclass(frozen=True)
class BeamTable:
    """Cells entered by each beam from a cell centre, in order along the ray.

    Attributes:
        offsets: ``[num_beams, K, 2]`` int64, ``(d_row, d_col)`` of each entered cell
            relative to the robot's cell.
        entry: ``[num_beams, K]`` float32, distance in metres at which the ray enters
            that cell (non-decreasing along ``K``; ``max_range`` on padding).
        valid: ``[num_beams, K]`` bool, ``True`` for cells entered at a distance
            ``< max_range``, ``False`` on padding.
        max_range: the range in metres.
    """

    offsets: torch.Tensor
    entry: torch.Tensor
    valid: torch.Tensor
    max_range: float

    @property
    def num_beams(self) -> int:
        """Number of beams."""
        return self.offsets.shape[0]

    def to(self, device: torch.device | str) -> BeamTable:
        """The same table with its tensors on ``device``."""
        return BeamTable(
            self.offsets.to(device), self.entry.to(device), self.valid.to(device), self.max_range
        )


def beam_angles(num_beams: int = NUM_BEAMS) -> torch.Tensor:
    """Beam directions ``k * 360° / num_beams`` in radians, ``[num_beams]`` float32.

    >>> a = beam_angles()
    >>> a.shape, round(math.degrees(a[1].item()), 4)
    (torch.Size([144]), 2.5)
    """
    num_beams = _positive_int("num_beams", num_beams)
    return torch.arange(num_beams, dtype=torch.float64).mul(2 * math.pi / num_beams).float()


def _direction(k: int, num_beams: int) -> tuple[float, float]:
    """``(cos, sin)`` of beam ``k``, exact on the axes so that no spurious crossing appears."""
    quarter, rem = divmod(4 * k, num_beams)
    if rem == 0:
        return ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[quarter % 4]
    theta = 2 * math.pi * k / num_beams
    return math.cos(theta), math.sin(theta)


def _traverse(dx: float, dy: float, max_range: float) -> list[tuple[int, int, float]]:
    """Cells ``(d_row, d_col, entry)`` entered before ``max_range`` along ``(dx, dy)``."""
    sx = 1 if dx > 0 else -1
    sy = 1 if dy > 0 else -1
    t_max_x = 0.5 / abs(dx) if dx != 0 else math.inf
    t_max_y = 0.5 / abs(dy) if dy != 0 else math.inf
    t_delta_x = 1.0 / abs(dx) if dx != 0 else math.inf
    t_delta_y = 1.0 / abs(dy) if dy != 0 else math.inf
    cx = cy = 0
    cells = []
    while True:
        t = min(t_max_x, t_max_y)
        if t >= max_range - _TIE * max_range:  # a cell entered exactly at max_range is not seen
            return cells
        if abs(t_max_x - t_max_y) <= _TIE * max(1.0, t):
            # exact corner: the two edge neighbours and the diagonal cell are touched
            cells += [(cy, cx + sx, t), (cy + sy, cx, t), (cy + sy, cx + sx, t)]
            cx, cy = cx + sx, cy + sy
            t_max_x += t_delta_x
            t_max_y += t_delta_y
        elif t_max_x < t_max_y:
            cx += sx
            cells.append((cy, cx, t))
            t_max_x += t_delta_x
        else:
            cy += sy
            cells.append((cy, cx, t))
            t_max_y += t_delta_y


@functools.lru_cache(maxsize=8)
def _cpu_table(num_beams: int, max_range: float) -> BeamTable:
    if num_beams % 4 == 0:
        # trace one quadrant; the others are its exact quarter turns, (dr, dc) -> (dc, -dr),
        # so that the lidar of a rotated map is exactly the rotated lidar
        quarter = [_traverse(*_direction(k, num_beams), max_range) for k in range(num_beams // 4)]
        rays = list(quarter)
        for _ in range(3):
            quarter = [[(dc, -dr, t) for dr, dc, t in ray] for ray in quarter]
            rays += quarter
    else:
        rays = [_traverse(*_direction(k, num_beams), max_range) for k in range(num_beams)]
    k_max = max(1, *(len(r) for r in rays))
    offsets = torch.zeros(num_beams, k_max, 2, dtype=torch.int64)
    entry = torch.full((num_beams, k_max), float(max_range), dtype=torch.float64)
    valid = torch.zeros(num_beams, k_max, dtype=torch.bool)
    for k, ray in enumerate(rays):
        for j, (d_row, d_col, t) in enumerate(ray):
            offsets[k, j, 0] = d_row
            offsets[k, j, 1] = d_col
            entry[k, j] = t
            valid[k, j] = True
    return BeamTable(offsets, entry.float(), valid, float(max_range))


def beam_table(
    num_beams: int = NUM_BEAMS,
    max_range: float = MAX_RANGE,
    device: torch.device | str | None = None,
) -> BeamTable:
    """The exact traversal of every beam from a cell centre (cached; computed once).

    Args:
        num_beams: beams evenly spaced over 360°, beam ``k`` at ``k * 360° / num_beams``.
        max_range: range in metres (> 0).
        device: where the returned tensors live (CPU by default).

    Returns:
        :class:`BeamTable` with ``offsets [num_beams, K, 2]``, ``entry [num_beams, K]``
        and ``valid [num_beams, K]``.

    >>> t = beam_table()
    >>> t.offsets[0, :3].tolist(), t.entry[0, :3].tolist()   # beam 0 runs along +col
    ([[0, 1], [0, 2], [0, 3]], [0.5, 1.5, 2.5])
    >>> t.offsets[18, :3].tolist()   # 45°: both edge neighbours and the diagonal cell
    [[0, 1], [1, 0], [1, 1]]
    """
    num_beams = _positive_int("num_beams", num_beams)
    max_range = _positive_float("max_range", max_range)
    table = _cpu_table(num_beams, max_range)
    return table if device is None else table.to(device)


def lidar_scan(
    grid: torch.Tensor, position: torch.Tensor, table: BeamTable | None = None
) -> torch.Tensor:
    """Lidar readings of robots at ``position`` on ``grid``, batched.

    Args:
        grid: ``[B, H, W]`` bool, ``True`` = occupied.
        position: ``[B, 2]`` int64 ``(row, col)`` cells (inside the grid).
        table: beam traversal to use (default :func:`beam_table()`).

    Returns:
        ``[B, num_beams]`` float32 distances in metres, ``table.max_range`` where no
        occupied cell is entered closer than that.

    >>> grid = torch.zeros(1, 3, 3, dtype=torch.bool)
    >>> grid[0, 1, 2] = True                    # a wall cell right of the centre
    >>> z = lidar_scan(grid, torch.tensor([[1, 1]]))
    >>> z[0, 0].item(), round(z[0, 18].item(), 4), z[0, 36].item()   # 0°, 45°, 90°
    (0.5, 0.7071, 1.5)
    """
    if grid.ndim != 3 or grid.dtype != torch.bool:
        raise ValueError(
            f"grid must be a [B, H, W] bool tensor, got shape {tuple(grid.shape)} {grid.dtype}"
        )
    if position.shape != (grid.shape[0], 2) or position.dtype != torch.int64:
        raise ValueError(
            f"position must be a [B, 2] = [{grid.shape[0]}, 2] int64 tensor, got shape "
            f"{tuple(position.shape)} {position.dtype}"
        )
    if table is None:
        table = beam_table(device=grid.device)
    elif table.offsets.device != grid.device:
        table = table.to(grid.device)
    b, h, w = grid.shape
    base = torch.arange(b, device=grid.device).mul_(h * w)
    return _trace(grid.reshape(-1), base, position, (h, w), table)


def _trace(
    occupied: torch.Tensor,
    base: torch.Tensor,
    position: torch.Tensor,
    shape: tuple[int, int],
    table: BeamTable,
) -> torch.Tensor:
    """Readings ``[N, num_beams]`` for robots at ``position`` [N, 2] of ``H x W`` grids stored
    flat in ``occupied``, robot ``n``'s grid starting at index ``base[n]``."""
    h, w = shape
    rows = position[:, 0, None, None] + table.offsets[..., 0]
    cols = position[:, 1, None, None] + table.offsets[..., 1]
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    flat = base[:, None, None] + rows.clamp(0, h - 1) * w + cols.clamp(0, w - 1)
    hit = (occupied[flat] | ~inside) & table.valid
    dist = torch.where(hit, table.entry, torch.inf).amin(dim=-1)
    return torch.where(torch.isinf(dist), table.max_range, dist)
