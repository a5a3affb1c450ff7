"""memnav_rl.evaluation: the paper's test-set metrics (§VII) and VC-dimension estimate (§VI).

Metrics: :func:`evaluate` scores a policy on a test set (success, classification
accuracy, A* ratio), :class:`EvalResult` aggregates the episodes as in Tables III–IV and
Fig. 5, :func:`interpolation_set` / :func:`extrapolation_set` are the paper's fixed sets.
"""

# --- metrics (paper §VII) ---
from memnav_rl.evaluation.confidence import bootstrap_interval, wilson_interval
from memnav_rl.evaluation.eval_sets import (
    EXTRAP_MAX_STEPS,
    INTERP_MAX_STEPS,
    EvalSet,
    eval_set,
    extrapolation_set,
    interpolation_set,
)
from memnav_rl.evaluation.metrics import evaluate
from memnav_rl.evaluation.paper_tables import PAPER_RESULTS, paper_table
from memnav_rl.evaluation.results import (
    EvalResult,
    Trajectory,
    comparison_markdown,
    write_rows_csv,
)

__all__ = [
    "EXTRAP_MAX_STEPS",
    "INTERP_MAX_STEPS",
    "PAPER_RESULTS",
    "EvalResult",
    "EvalSet",
    "Trajectory",
    "bootstrap_interval",
    "comparison_markdown",
    "eval_set",
    "evaluate",
    "extrapolation_set",
    "interpolation_set",
    "paper_table",
    "wilson_interval",
    "write_rows_csv",
]
