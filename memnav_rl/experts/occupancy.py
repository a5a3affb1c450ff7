"""Occupancy-grid mapping from lidar scans at a known pose (paper §III, the expert's map).

Each env keeps a grid over the canvas with three states per cell: :data:`UNKNOWN`,
:data:`FREE` and :data:`OCCUPIED`. A scan taken at the robot's cell updates it through the
environment's own beam traversal (:func:`memnav_rl.envs.lidar.beam_table`: for beam ``k``
the cells ``offsets[k, j]`` entered at distance ``entry[k, j]``), so the map inverts exactly
the sensor that produced the scan:

- every cell a beam with reading ``d`` enters at a distance ``< d`` is free;
- if ``d < max_range``, the cell entered at exactly ``d`` (the hit cell) is occupied. On
  the diagonals a ray can touch several cells at the same distance (an exact lattice
  corner); the hit is then marked only when it is unambiguous: exactly one of those
  cells is neither known free nor already explained as occupied (a known obstacle or a
  cell outside the map, which counts as occupied); otherwise the cells stay as they are;
- the robot's own cell is free.

The sensor is exact and the world static, so the map only ever gains knowledge; a cell
once occupied stays occupied. Cells outside the env's map extent (a ``(row0, col0, H, W)``
box on the canvas) count as occupied and are never written. Frees are applied for the
whole scan before hits, so the result does not depend on the order of the beams.
"""

from __future__ import annotations

import numpy as np
import torch
from numba import njit

from memnav_rl.envs.lidar import BeamTable, beam_table

__all__ = ["FREE", "OCCUPIED", "UNKNOWN", "update_occupancy"]

#: Cell never seen by any beam (the planner treats it as free).
UNKNOWN: int = 0
#: Cell a beam crossed before its reading, or the robot's own cell.
FREE: int = 1
#: Cell a beam hit.
OCCUPIED: int = 2

# Readings and table entries are the same float32 numbers; distinct entries along one ray
# are at least 0.06 m apart, so this only absorbs rounding.
_TOL = 1e-4


@njit(cache=True)
def _scan_update(occ, r, c, scan, d_row, d_col, entry, n_valid, max_range, extent, first_hit,
                 new_cells):
    """Apply one scan to one env's map; return how many cells became occupied.

    Args:
        occ: ``[H, W]`` uint8 map of this env (modified in place).
        r, c: the robot's cell.
        scan: ``[num_beams]`` float32 readings in metres.
        d_row, d_col: ``[num_beams, K]`` offsets of the cells each beam enters, in order.
        entry: ``[num_beams, K]`` distances at which they are entered.
        n_valid: ``[num_beams]`` how many of the ``K`` entries are real (not padding).
        max_range: the sensor range in metres.
        extent: ``[4]`` ``(row0, col0, height, width)`` of the env's map on the canvas.
        first_hit: ``[num_beams]`` int scratch.
        new_cells: ``[num_beams]`` int output: flat ``row * W + col`` of the new obstacles.
    """
    width = occ.shape[1]
    flat = occ.reshape(-1)
    r0, c0 = extent[0], extent[1]
    r1, c1 = r0 + extent[2], c0 + extent[3]
    v = r * width + c
    if flat[v] == UNKNOWN:
        flat[v] = FREE
    num_beams = entry.shape[0]
    # pass 1: cells entered before the reading are free
    for k in range(num_beams):
        d = scan[k] - _TOL
        hit = -1
        for j in range(n_valid[k]):
            if entry[k, j] >= d:
                hit = j
                break
            rr = r + d_row[k, j]
            cc = c + d_col[k, j]
            if rr < r0 or rr >= r1 or cc < c0 or cc >= c1:
                break  # outside the map: the ray cannot have gone on
            v = rr * width + cc
            if flat[v] == UNKNOWN:
                flat[v] = FREE
        first_hit[k] = hit
    # pass 2: the hit cell, where it is unambiguous
    n_new = 0
    for k in range(num_beams):
        d = scan[k]
        j0 = first_hit[k]
        if d >= max_range - _TOL or j0 < 0:
            continue
        n_cand = 0
        cand = -1
        explained = False
        for j in range(j0, n_valid[k]):
            if entry[k, j] > d + _TOL:
                break
            rr = r + d_row[k, j]
            cc = c + d_col[k, j]
            if rr < r0 or rr >= r1 or cc < c0 or cc >= c1:
                explained = True
                break
            v = rr * width + cc
            state = flat[v]
            if state == OCCUPIED:
                explained = True
                break
            if state == UNKNOWN:
                n_cand += 1
                cand = v
        if not explained and n_cand == 1:
            flat[cand] = OCCUPIED
            new_cells[n_new] = cand
            n_new += 1
    return n_new


@njit(cache=True)
def _update_batch(occ, scans, positions, d_row, d_col, entry, n_valid, max_range, extents, mask,
                  n_new):
    first_hit = np.empty(entry.shape[0], dtype=np.int64)
    new_cells = np.empty(entry.shape[0], dtype=np.int64)
    for b in range(occ.shape[0]):
        if mask[b]:
            n_new[b] = _scan_update(
                occ[b], positions[b, 0], positions[b, 1], scans[b], d_row, d_col, entry, n_valid,
                max_range, extents[b], first_hit, new_cells,
            )


def table_arrays(
    table: BeamTable | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """The beam table as contiguous numpy arrays for the compiled kernels: ``(d_row
    [num_beams, K] int64, d_col [num_beams, K] int64, entry [num_beams, K] float32, n_valid
    [num_beams] int64, max_range)`` (default table: :func:`~memnav_rl.envs.lidar.beam_table`).

    >>> d_row, d_col, entry, n_valid, max_range = table_arrays()
    >>> d_col[0, :3].tolist(), int(n_valid[0]), max_range   # beam 0: along +col, 5 cells
    ([1, 2, 3], 5, 5.0)
    """
    table = beam_table() if table is None else table
    valid = table.valid.cpu().numpy().astype(np.bool_)
    n_valid = valid.sum(axis=1).astype(np.int64)
    if not (valid == (np.arange(valid.shape[1]) < n_valid[:, None])).all():
        raise ValueError("table.valid must mark a prefix of each beam's cells")
    offsets = table.offsets.cpu().numpy().astype(np.int64)
    return (
        np.ascontiguousarray(offsets[..., 0]),
        np.ascontiguousarray(offsets[..., 1]),
        np.ascontiguousarray(table.entry.cpu().numpy().astype(np.float32)),
        n_valid,
        float(table.max_range),
    )


def _np(x: object, dtype: type, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    return np.ascontiguousarray(np.asarray(x, dtype=dtype))


def update_occupancy(
    occ: np.ndarray,
    lidar: np.ndarray | torch.Tensor,
    position: np.ndarray | torch.Tensor,
    extent: np.ndarray | torch.Tensor | None = None,
    table: BeamTable | None = None,
    mask: np.ndarray | torch.Tensor | None = None,
) -> np.ndarray:
    """Update a batch of occupancy grids in place from one scan each.

    Args:
        occ: ``[B, H, W]`` uint8 maps (:data:`UNKNOWN` / :data:`FREE` / :data:`OCCUPIED`),
            modified in place.
        lidar: ``[B, num_beams]`` readings in metres, taken at ``position``.
        position: ``[B, 2]`` ``(row, col)`` cells of the robots.
        extent: ``[B, 4]`` ``(row0, col0, height, width)`` of each env's map on the canvas;
            default the whole canvas. Cells outside count as occupied.
        table: the beam table the scans were taken with (default
            :func:`~memnav_rl.envs.lidar.beam_table`).
        mask: ``[B]`` bool, update only these envs (default all).

    Returns:
        ``[B]`` int64, how many cells of each map became occupied.

    >>> from memnav_rl.envs.lidar import lidar_scan
    >>> grid = torch.zeros(1, 5, 5, dtype=torch.bool)
    >>> grid[0, 2, 4] = True
    >>> pos = torch.tensor([[2, 2]])
    >>> occ = np.zeros((1, 5, 5), dtype=np.uint8)
    >>> update_occupancy(occ, lidar_scan(grid, pos), pos).tolist()
    [1]
    >>> occ[0, 2].tolist()   # robot at col 2, free at col 3, the wall hit at col 4
    [1, 1, 1, 1, 2]
    """
    if not (isinstance(occ, np.ndarray) and occ.dtype == np.uint8 and occ.ndim == 3):
        raise TypeError(
            f"occ must be a [B, H, W] uint8 numpy array, got {type(occ).__name__} "
            f"{getattr(occ, 'dtype', None)} {getattr(occ, 'shape', None)}"
        )
    if not occ.flags.c_contiguous:
        raise ValueError("occ must be C-contiguous (it is updated in place)")
    n_env, h, w = occ.shape
    d_row, d_col, entry, n_valid, max_range = table_arrays(table)
    scans = _np(lidar, np.float32, "lidar")
    positions = _np(position, np.int64, "position")
    if scans.shape != (n_env, entry.shape[0]):
        raise ValueError(f"lidar must have shape [{n_env}, {entry.shape[0]}], got {scans.shape}")
    if positions.shape != (n_env, 2):
        raise ValueError(f"position must have shape [{n_env}, 2], got {positions.shape}")
    if extent is None:
        extents = np.tile(np.array([0, 0, h, w], dtype=np.int64), (n_env, 1))
    else:
        extents = _np(extent, np.int64, "extent")
        if extents.shape != (n_env, 4):
            raise ValueError(f"extent must have shape [{n_env}, 4], got {extents.shape}")
    _check_inside(positions, extents, h, w)
    masks = np.ones(n_env, np.bool_) if mask is None else _np(mask, np.bool_, "mask").reshape(-1)
    n_new = np.zeros(n_env, dtype=np.int64)
    _update_batch(
        occ, scans, positions, d_row, d_col, entry, n_valid, max_range, extents, masks, n_new
    )
    return n_new


def _check_inside(
    positions: np.ndarray, extents: np.ndarray, h: int, w: int, name: str = "position"
) -> None:
    r0, c0 = extents[:, 0], extents[:, 1]
    r1, c1 = r0 + extents[:, 2], c0 + extents[:, 3]
    if (r0 < 0).any() or (c0 < 0).any() or (r1 > h).any() or (c1 > w).any():
        raise ValueError(f"extent boxes must lie inside the canvas ({h}, {w}), got {extents.tolist()}")
    r, c = positions[:, 0], positions[:, 1]
    bad = (r < r0) | (r >= r1) | (c < c0) | (c >= c1)
    if bad.any():
        raise ValueError(
            f"{name} must lie inside each env's map extent, got {positions[bad].tolist()} "
            f"outside {extents[bad].tolist()}"
        )
