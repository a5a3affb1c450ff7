"""memnav_rl.evaluation: the paper's test-set metrics (§VII) and VC-dimension estimate (§VI).

Metrics: :func:`evaluate` scores a policy on a test set (success, classification
accuracy, A* ratio), :class:`EvalResult` aggregates the episodes as in Tables III–IV and
Fig. 5, :func:`interpolation_set` / :func:`extrapolation_set` are the paper's fixed sets.
:func:`evaluate_se2` and :class:`SE2EvalResult` are the same for the SE(2) robot (success,
collision rate, path-length ratio against the expert, time to goal, per length;
:func:`ends_in_two_step_cycle` flags a greedy episode locked in a turn-left/turn-right
cycle).

The VC estimate and the other generalization measures (paper §VI) live in the sub-package
:mod:`memnav_rl.evaluation.generalization`; their old module paths
(``memnav_rl.evaluation.vc``, ``.svm``, ``.enclosing_ball``, ``.proxqp``) name the same
module objects, so imports and monkeypatches written against them keep working.
"""

import sys as _sys

# --- metrics (paper §VII) ---
from memnav_rl.evaluation.confidence import bootstrap_interval, seed_interval, wilson_interval
from memnav_rl.evaluation.eval_sets import (
    EXTRAP_MAX_STEPS,
    INTERP_MAX_STEPS,
    EvalSet,
    eval_set,
    extrapolation_set,
    interpolation_set,
)
from memnav_rl.evaluation.generalization import (  # the VC estimate (paper §VI)
    Ball,
    SVMResult,
    VCClassEstimate,
    VCDataset,
    VCEstimate,
    collect_vc_dataset,
    estimate_vc,
    linear_svm,
    min_enclosing_ball,
    vc_table,
)
from memnav_rl.evaluation.metrics import evaluate
from memnav_rl.evaluation.paper_tables import PAPER_RESULTS, paper_table
from memnav_rl.evaluation.results import (
    EvalResult,
    Trajectory,
    comparison_markdown,
    write_rows_csv,
)
from memnav_rl.evaluation.se2_eval import (  # the SE(2) robot (beyond the paper)
    EXPLORATIONS,
    SE2_MAX_STEPS,
    TWO_STEP_CYCLE_STEPS,
    SE2EvalResult,
    SE2Trajectory,
    SE2Validation,
    ends_in_two_step_cycle,
    evaluate_se2,
    se2_eval_set,
    se2_labelled_env,
)

# The modules' paths from before the sub-package: the same objects under the old names.
for _name in ("enclosing_ball", "proxqp", "svm", "vc"):
    _sys.modules[f"{__name__}.{_name}"] = _sys.modules[f"{__name__}.generalization.{_name}"]
del _name

__all__ = [
    "EXPLORATIONS",
    "EXTRAP_MAX_STEPS",
    "INTERP_MAX_STEPS",
    "PAPER_RESULTS",
    "SE2_MAX_STEPS",
    "TWO_STEP_CYCLE_STEPS",
    "Ball",
    "EvalResult",
    "EvalSet",
    "SE2EvalResult",
    "SE2Trajectory",
    "SE2Validation",
    "SVMResult",
    "Trajectory",
    "VCClassEstimate",
    "VCDataset",
    "VCEstimate",
    "bootstrap_interval",
    "collect_vc_dataset",
    "comparison_markdown",
    "ends_in_two_step_cycle",
    "estimate_vc",
    "eval_set",
    "evaluate",
    "evaluate_se2",
    "extrapolation_set",
    "interpolation_set",
    "linear_svm",
    "min_enclosing_ball",
    "paper_table",
    "se2_eval_set",
    "se2_labelled_env",
    "seed_interval",
    "vc_table",
    "wilson_interval",
    "write_rows_csv",
]
