"""U-shaped obstacle maps of the paper's grid world (§VI-A, Fig. 1, Table I).

A map is a boolean occupancy grid ``grid[row, col]`` (``True`` = wall, one cell = 1 m)
holding one U-shaped obstacle: two parallel walls of ``length`` cells (thickness 1) around
a corridor of ``width`` free cells. A *cul-de-sac* closes the far end with a third wall;
*parallel walls* leave it open. The start and the goal lie on the corridor's axis, the
start ``start_offset`` cells before the opening and the goal ``goal_offset`` cells beyond
the obstacle's last cell (beyond the closing wall for a cul-de-sac). At least ``margin``
free cells surround the obstacle, the start and the goal, so the robot can always go
around; the outermost ring of the map is wall.

Canonical frame (orientation 0): the corridor runs along +col (world +x), the opening
faces ``col = 0`` and the goal lies to the right of the obstacle. Other
orientations rotate the whole canonical map with ``np.rot90(grid, k=orientation // 90)``,
i.e. counter-clockwise *as displayed* with row 0 at the top: at 90° the robot travels up
(decreasing row) from start to goal, at 180° left, at 270° down. A cell ``(r, c)`` of the
canonical ``H x W`` map goes to ``(W - 1 - c, r)`` under one such quarter turn.

Canonical layout (``length=3``, ``width=1``, defaults, cul-de-sac; ``S`` start, ``G`` goal)::

    ################
    #..............#
    #..............#
    #.....####.....#
    #..S.....#..G..#
    #.....####.....#
    #..............#
    #..............#
    ################
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from memnav_rl._checks import _int_at_least

__all__ = ["KINDS", "MAP_SETS", "ORIENTATIONS", "MapSpec", "map_set"]

#: Obstacle kinds: a closed U (cul-de-sac) and an open one (parallel walls).
KINDS: tuple[str, ...] = ("cul_de_sac", "parallel_walls")
#: Orientations in degrees, counter-clockwise as displayed (row 0 at the top).
ORIENTATIONS: tuple[int, ...] = (0, 90, 180, 270)
#: Names accepted by :func:`map_set`.
MAP_SETS: tuple[str, ...] = ("train", "interp", "extrap")

_TRAIN_LENGTHS = tuple(range(2, 21, 2))
_INTERP_LENGTHS = tuple(range(3, 20, 2))
_EXTRAP_LENGTHS = tuple(range(20, 121))
_INTERP_SIZE = 100


@dataclasses.dataclass(frozen=True)
class MapSpec:
    """Parameters of one U-obstacle map; :meth:`build` turns them into a grid.

    Args:
        kind: ``"cul_de_sac"`` (far end closed) or ``"parallel_walls"`` (far end open).
        length: number of corridor cells along the axis (metres), ``>= 1``.
        orientation: 0, 90, 180 or 270 degrees (see the module docstring).
        width: free corridor cells across the axis, ``>= 1`` (the paper narrows it to 1 so
            that lidar readings entering and leaving are identical).
        start_offset: cells from the start to the first corridor cell, ``>= 1``.
        goal_offset: cells from the obstacle's last cell to the goal, ``>= 1``.
        margin: free cells around obstacle, start and goal, ``>= 2``.

    Every field is validated on construction; a bad value raises ``ValueError`` naming
    the field.

    >>> spec = MapSpec("cul_de_sac", length=3, orientation=0)
    >>> grid, start, goal = spec.build()
    >>> grid.shape, start, goal
    ((9, 16), (4, 3), (4, 12))
    >>> MapSpec("cul_de_sac", length=3, orientation=90).build()[1:]
    ((12, 4), (3, 4))
    """

    kind: Literal["cul_de_sac", "parallel_walls"]
    length: int
    orientation: int
    width: int = 1
    start_offset: int = 3
    goal_offset: int = 3
    margin: int = 2

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"MapSpec.kind must be one of {KINDS}, got {self.kind!r}")
        set_ = object.__setattr__
        set_(self, "length", _int_at_least("MapSpec.length", self.length, 1))
        if (
            isinstance(self.orientation, bool)
            or not isinstance(self.orientation, (int, np.integer))
            or int(self.orientation) not in ORIENTATIONS
        ):
            raise ValueError(
                f"MapSpec.orientation must be one of {ORIENTATIONS} (degrees), "
                f"got {self.orientation!r}"
            )
        set_(self, "orientation", int(self.orientation))
        set_(self, "width", _int_at_least("MapSpec.width", self.width, 1))
        set_(self, "start_offset", _int_at_least("MapSpec.start_offset", self.start_offset, 1))
        set_(self, "goal_offset", _int_at_least("MapSpec.goal_offset", self.goal_offset, 1))
        set_(self, "margin", _int_at_least("MapSpec.margin", self.margin, 2))

    @property
    def cul_de_sac(self) -> bool:
        """Whether the far end of the corridor is closed."""
        return self.kind == "cul_de_sac"

    @property
    def canonical_shape(self) -> tuple[int, int]:
        """``(H, W)`` of the orientation-0 map, border included."""
        h = 2 * (self.margin + 1) + self.width + 2
        w = self._goal_col() + self.margin + 2
        return h, w

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` of the built map, border included."""
        h, w = self.canonical_shape
        return (w, h) if self.orientation in (90, 270) else (h, w)

    def _first_col(self) -> int:
        # border (1) + margin + start cell (1) + start_offset - 1 free cells to the opening
        return self.margin + 1 + self.start_offset

    def _goal_col(self) -> int:
        last = self._first_col() + self.length - 1 + (1 if self.cul_de_sac else 0)
        return last + self.goal_offset

    def axis_row(self) -> int:
        """Canonical row of the corridor axis (its centre row; the upper one if ``width`` is even)."""
        return self.margin + 2 + (self.width - 1) // 2

    def build_canonical(self) -> tuple[np.ndarray, tuple[int, int], tuple[int, int]]:
        """The orientation-0 map: ``(grid [H, W] bool, start (r, c), goal (r, c))``."""
        h, w = self.canonical_shape
        grid = np.zeros((h, w), dtype=np.bool_)
        grid[0, :] = grid[-1, :] = True
        grid[:, 0] = grid[:, -1] = True
        top = self.margin + 1
        bottom = top + self.width + 1
        c0 = self._first_col()
        grid[top, c0 : c0 + self.length] = True
        grid[bottom, c0 : c0 + self.length] = True
        if self.cul_de_sac:
            grid[top : bottom + 1, c0 + self.length] = True
        axis = self.axis_row()
        start = (axis, self.margin + 1)
        goal = (axis, self._goal_col())
        return grid, start, goal

    def build(self) -> tuple[np.ndarray, tuple[int, int], tuple[int, int]]:
        """The map in its orientation: ``(grid [H, W] bool, start (r, c), goal (r, c))``.

        ``grid`` is a fresh array (``True`` = wall, border included); start and goal are
        free cells on the corridor axis.
        """
        grid, start, goal = self.build_canonical()
        for _ in range(self.orientation // 90):
            w = grid.shape[1]
            start = (w - 1 - start[1], start[0])
            goal = (w - 1 - goal[1], goal[0])
            grid = np.rot90(grid)
        return np.ascontiguousarray(grid), start, goal


def map_set(name: str, seed: int = 0) -> list[MapSpec]:
    """A named family of maps (paper Table I), deterministic given ``seed``.

    - ``"train"``: every ``(kind, length, orientation)`` with length in 2..20 even —
      2 x 10 x 4 = 80 maps, in that nested order; ``seed`` is unused.
    - ``"interp"``: the paper's 100-map interpolation test set — 50 cul-de-sacs and 50
      parallel walls, each drawn with ``seed`` from the 9 x 4 (length 3..19 odd,
      orientation) combinations (every combination once, then the rest without repeats
      within a kind until the 50 are reached).
    - ``"extrap"``: 2 maps per length 20..120 inclusive, one per kind, orientation drawn
      with ``seed`` — 202 maps (the paper's caption says 200, but its range 20–120
      inclusive has 101 lengths).

    >>> len(map_set("train")), len(map_set("interp")), len(map_set("extrap"))
    (80, 100, 202)
    >>> map_set("interp", seed=1) == map_set("interp", seed=1)
    True
    """
    if name not in MAP_SETS:
        raise ValueError(f"map_set name must be one of {MAP_SETS}, got {name!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"map_set seed must be an int, got {seed!r}")
    if name == "train":
        return [
            MapSpec(kind, length, orientation)
            for kind in KINDS
            for length in _TRAIN_LENGTHS
            for orientation in ORIENTATIONS
        ]
    rng = np.random.default_rng(int(seed))
    if name == "interp":
        combos = [(length, o) for length in _INTERP_LENGTHS for o in ORIENTATIONS]
        per_kind = _INTERP_SIZE // len(KINDS)
        specs = []
        for kind in KINDS:
            first = rng.permutation(len(combos))
            extra = rng.permutation(len(combos))[: per_kind - len(combos)]
            for i in np.concatenate([first, extra]):
                length, orientation = combos[int(i)]
                specs.append(MapSpec(kind, length, orientation))
        order = rng.permutation(len(specs))
        return [specs[int(i)] for i in order]
    orientations = rng.choice(ORIENTATIONS, size=(len(_EXTRAP_LENGTHS), len(KINDS)))
    return [
        MapSpec(kind, length, int(orientations[i, j]))
        for i, length in enumerate(_EXTRAP_LENGTHS)
        for j, kind in enumerate(KINDS)
    ]
