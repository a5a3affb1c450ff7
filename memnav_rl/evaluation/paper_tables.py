"""The published numbers of paper Tables II (VC estimates), III (interpolation) and IV (extrapolation).

These are Chen et al.'s (2017) reported figures, kept verbatim so that our results can be
printed beside them; they are *not* results of this package. Units as in the paper:
success and classification accuracy in percent, the A* ratio as a plain ratio.
"""

from __future__ import annotations

__all__ = [
    "ARCH_NAMES",
    "KIND_NAMES",
    "PAPER_RESULTS",
    "PAPER_SOURCE",
    "PAPER_TABLE_II",
    "paper_table",
]

#: Display names of the architectures (``make_policy`` arch -> the paper's row label).
ARCH_NAMES: dict[str, str] = {
    "ff": "FF",
    "lstm": "LSTM",
    "dnc": "DNC LSTM",
    "dnc_reg": "regularized DNC LSTM",
}

#: Display names of the obstacle kinds (``MapSpec.kind`` -> the paper's "Map Type"), in the
#: paper's row order.
KIND_NAMES: dict[str, str] = {
    "parallel_walls": "Parallel Walls",
    "cul_de_sac": "Cul-de-sac",
}

#: Where each test set's numbers are printed in the paper.
PAPER_SOURCE: dict[str, str] = {
    "interp": "Chen et al. 2017, Table III (interpolation, 100 maps, 200-step limit)",
    "extrap": "Chen et al. 2017, Table IV (extrapolation, lengths 20-120 m, 500-step limit)",
}

# (success %, class. acc %, A* ratio) per test set, architecture and map type, as published.
_PUBLISHED: dict[str, dict[str, dict[str, tuple[float, float, float]]]] = {
    "interp": {
        "ff": {"parallel_walls": (84.0, 61.9, 1.194), "cul_de_sac": (52.0, 54.1, 0.709)},
        "lstm": {"parallel_walls": (100.0, 100.0, 1.000), "cul_de_sac": (100.0, 98.9, 1.011)},
        "dnc": {"parallel_walls": (100.0, 100.0, 1.000), "cul_de_sac": (100.0, 98.6, 1.020)},
        "dnc_reg": {
            "parallel_walls": (100.0, 100.0, 1.000),
            "cul_de_sac": (100.0, 98.9, 1.013),
        },
    },
    "extrap": {
        "ff": {"parallel_walls": (75.5, 65.1, 1.041), "cul_de_sac": (47.5, 58.9, 0.375)},
        "lstm": {"parallel_walls": (100.0, 76.8, 1.660), "cul_de_sac": (100.0, 84.1, 0.891)},
        "dnc": {"parallel_walls": (56.5, 65.9, 1.781), "cul_de_sac": (54.5, 69.7, 0.892)},
        "dnc_reg": {
            "parallel_walls": (100.0, 100.0, 1.000),
            "cul_de_sac": (100.0, 99.9, 0.994),
        },
    },
}

#: ``PAPER_RESULTS[test_set][arch][kind]`` is a dict with ``success_pct``,
#: ``class_acc_pct`` and ``astar_ratio`` as printed in the paper.
PAPER_RESULTS: dict[str, dict[str, dict[str, dict[str, float]]]] = {
    test_set: {
        arch: {
            kind: {"success_pct": s, "class_acc_pct": a, "astar_ratio": r}
            for kind, (s, a, r) in kinds.items()
        }
        for arch, kinds in archs.items()
    }
    for test_set, archs in _PUBLISHED.items()
}


def paper_table(test_set: str) -> list[dict[str, object]]:
    """The paper's table for one test set, one row per (architecture, map type).

    Args:
        test_set: ``"interp"`` (Table III) or ``"extrap"`` (Table IV).

    Returns:
        Rows in the paper's order with keys ``arch``, ``model`` (display name), ``kind``,
        ``map_type``, ``success_pct``, ``class_acc_pct``, ``astar_ratio`` and ``source``.

    >>> rows = paper_table("extrap")
    >>> rows[-1]["model"], rows[-1]["map_type"], rows[-1]["class_acc_pct"]
    ('regularized DNC LSTM', 'Cul-de-sac', 99.9)
    """
    if test_set not in PAPER_RESULTS:
        raise ValueError(f"test_set must be one of {sorted(PAPER_RESULTS)}, got {test_set!r}")
    rows: list[dict[str, object]] = []
    for arch, kinds in PAPER_RESULTS[test_set].items():
        for kind, values in kinds.items():
            rows.append(
                {
                    "arch": arch,
                    "model": ARCH_NAMES[arch],
                    "kind": kind,
                    "map_type": KIND_NAMES[kind],
                    **values,
                    "source": PAPER_SOURCE[test_set],
                }
            )
    return rows


#: The paper's Table II: model -> (radius, {action: (η_est, margin, nSV, training error %)}).
PAPER_TABLE_II: dict[str, tuple[float, dict[str, tuple[float, float, int, float]]]] = {
    "ff": (
        37.2,
        {
            "down": (8558.6, 0.40, 340, 6.7),
            "right": (5740.4, 0.49, 432, 9.0),
            "up": (8016.7, 0.42, 438, 6.7),
            "left": (7698.9, 0.42, 335, 9.0),
        },
    ),
    "lstm": (
        4.63,
        {
            "down": (165.1, 0.36, 39, 0.1),
            "right": (34.8, 0.79, 24, 0.0),
            "up": (48.4, 0.67, 30, 0.0),
            "left": (170.1, 0.36, 38, 0.1),
        },
    ),
    "dnc": (
        9.42,
        {
            "down": (450.3, 0.44, 33, 0.3),
            "right": (659.4, 0.37, 28, 0.4),
            "up": (1221.4, 0.27, 38, 0.4),
            "left": (386.1, 0.48, 26, 0.3),
        },
    ),
    "dnc_reg": (
        0.94,
        {
            "down": (14.1, 0.25, 34, 0.5),
            "right": (11.2, 0.28, 17, 0.0),
            "up": (11.3, 0.28, 19, 0.0),
            "left": (11.9, 0.27, 33, 0.3),
        },
    ),
}
