"""The reproduction study of ``recipes/reproduce_paper.py``, one module per job.

- :mod:`study.protocols`: the study as data: its protocols, the runs they hold, where each run
  writes, aliases, when a run is done. Its names are re-exported here (``study.plan``,
  ``study.Run``, ``study.PROTOCOLS``, ...).
- :mod:`study.runs`: the finished runs as the report reads them (``RunResult``, ``load_runs``,
  ``run_metrics``).
- :mod:`study.tables`, :mod:`study.figures`: the report's tables, aggregate CSVs and figures.
- :mod:`study.claims`: the paper's claims, each judged by a stated rule.
- :mod:`study.regularization`: the λ sweeps' choice and the ``confirm`` protocol in words.
- :mod:`study.measures`: the generalization measures, pooled over the runs.
- :mod:`study.report`: ``docs/reproduction.md`` and the README's headline table.
- :mod:`study.zoo`: one weights-only checkpoint per (protocol, arch).

Only :mod:`study.protocols` is imported with the package (it needs the standard library and
PyYAML alone), so that planning and running the study does not load the report's numpy,
scipy and matplotlib.
"""

from .protocols import (
    ARCHS,
    BEYOND_ARCHS,
    CONFIRM_SEEDS,
    FAST_ARCHS,
    FAST_DNC_REG_L2,
    FAST_PINS,
    FAST_SEEDS,
    L2_SWEEP,
    MEASURES_FILE,
    NORMS,
    PAPER_L2_NORM,
    PAPER_SEEDS,
    POLICY_FILE,
    PROTOCOLS,
    STUDY_PINS,
    TEST_DRAWS,
    TEST_SETS,
    VC_EPISODES,
    Run,
    default_l2,
    hydra_value,
    is_done,
    plan,
    protocol_runs,
    read_status,
    run_by_key,
)

__all__ = [
    "ARCHS",
    "BEYOND_ARCHS",
    "CONFIRM_SEEDS",
    "FAST_ARCHS",
    "FAST_DNC_REG_L2",
    "FAST_PINS",
    "FAST_SEEDS",
    "L2_SWEEP",
    "MEASURES_FILE",
    "NORMS",
    "PAPER_L2_NORM",
    "PAPER_SEEDS",
    "POLICY_FILE",
    "PROTOCOLS",
    "STUDY_PINS",
    "TEST_DRAWS",
    "TEST_SETS",
    "VC_EPISODES",
    "Run",
    "default_l2",
    "hydra_value",
    "is_done",
    "plan",
    "protocol_runs",
    "read_status",
    "run_by_key",
]
