"""The paper's two fixed test sets (§VII-C, Tables I, III and IV).

- Interpolation: 100 maps with obstacle lengths 3–19 m (odd), orientations 0/90/180/270°,
  both kinds; episodes over 200 steps count as failures (Table III).
- Extrapolation: 2 maps per obstacle length 20–120 m (one cul-de-sac, one parallel walls),
  orientation drawn; episodes over 500 steps count as failures (Table IV). The range is
  inclusive, so the set has 202 maps (the paper's caption rounds to 200).

Both are fixed by a seed and shared by every architecture; the maps themselves come from
:func:`memnav_rl.envs.map_set`.
"""

from __future__ import annotations

from dataclasses import dataclass

from memnav_rl.envs import MapSpec, map_set

__all__ = [
    "EVAL_SET_NAMES",
    "EXTRAP_MAX_STEPS",
    "INTERP_MAX_STEPS",
    "EvalSet",
    "eval_set",
    "extrapolation_set",
    "interpolation_set",
]

#: Step limit of the interpolation test (paper Table III caption).
INTERP_MAX_STEPS = 200
#: Step limit of the extrapolation test (paper Table IV caption).
EXTRAP_MAX_STEPS = 500
#: Names accepted by :func:`eval_set`.
EVAL_SET_NAMES: tuple[str, ...] = ("interp", "extrap")


@dataclass(frozen=True)
class EvalSet:
    """A named, fixed list of maps with its step limit.

    Attributes:
        name: ``"interp"`` or ``"extrap"``.
        maps: the maps, in evaluation order.
        max_steps: the episode step limit.
        seed: the seed the maps were drawn with.
    """

    name: str
    maps: tuple[MapSpec, ...]
    max_steps: int
    seed: int

    def __len__(self) -> int:
        return len(self.maps)


def interpolation_set(seed: int = 0) -> EvalSet:
    """The 100-map interpolation test set with its 200-step limit.

    >>> ts = interpolation_set()
    >>> len(ts), ts.max_steps, sorted({m.length for m in ts.maps})
    (100, 200, [3, 5, 7, 9, 11, 13, 15, 17, 19])
    """
    return EvalSet("interp", tuple(map_set("interp", seed)), INTERP_MAX_STEPS, int(seed))


def extrapolation_set(seed: int = 0) -> EvalSet:
    """The extrapolation test set (2 maps per length 20..120) with its 500-step limit.

    >>> ts = extrapolation_set()
    >>> len(ts), ts.max_steps, min(m.length for m in ts.maps), max(m.length for m in ts.maps)
    (202, 500, 20, 120)
    """
    return EvalSet("extrap", tuple(map_set("extrap", seed)), EXTRAP_MAX_STEPS, int(seed))


def eval_set(name: str, seed: int = 0) -> EvalSet:
    """One of the paper's test sets by name: ``"interp"`` or ``"extrap"``.

    >>> eval_set("extrap").name
    'extrap'
    """
    if name == "interp":
        return interpolation_set(seed)
    if name == "extrap":
        return extrapolation_set(seed)
    raise ValueError(f"eval set name must be one of {EVAL_SET_NAMES}, got {name!r}")
