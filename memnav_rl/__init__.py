"""memnav_rl: memory architectures for robot navigation, as TorchRL components.

Reference implementation of Chen et al., "Neural Network Memory Architectures for
Autonomous Robot Navigation" (2017). Data flows one way through the wings:
``envs -> experts -> modules -> objectives -> trainers -> evaluation``.
"""

__version__ = "0.1.0"

# --- envs (paper §III, §VI-A) ---
from memnav_rl.envs import GridNavEnv, MapSpec, SE2NavEnv, map_set  # noqa: I001  (wings in data-flow order)

# --- experts (paper §III) ---
from memnav_rl.experts import AStarExpert, ExpertPolicy, SE2Expert, SE2ExpertPolicy, astar
from memnav_rl.experts import SE2LatticeExpert

# --- modules (paper §IV) ---
from memnav_rl.modules import DNCMemory, DNCModule, make_policy

# --- objectives (paper §V) ---
from memnav_rl.objectives import DAggerLoss

# --- trainers (paper §V, Alg. 1) ---
from memnav_rl.trainers import AsyncDAgger, LinearBeta, load_policy, save_checkpoint

# --- evaluation (paper §VI, §VII) ---
from memnav_rl.evaluation import (
    Ball,
    EvalResult,
    EvalSet,
    SVMResult,
    collect_vc_dataset,
    estimate_vc,
    eval_set,
    evaluate,
    extrapolation_set,
    interpolation_set,
    linear_svm,
    min_enclosing_ball,
)

# WindowStateCollector moved from the modules wing to the trainers; its old import paths
# (memnav_rl.modules, memnav_rl.modules.window_state) still work. The alias is set here,
# on the top floor, so no module of a lower wing imports from a higher one.
import memnav_rl.modules as _modules
import memnav_rl.modules.window_state as _window_state
import memnav_rl.trainers.window_state as _trainers_window_state

_modules.WindowStateCollector = _trainers_window_state.WindowStateCollector
_window_state.WindowStateCollector = _trainers_window_state.WindowStateCollector
del _modules, _window_state, _trainers_window_state

__all__ = ["AStarExpert", "AsyncDAgger", "Ball", "DAggerLoss", "DNCMemory", "DNCModule", "EvalResult", "EvalSet", "ExpertPolicy", "GridNavEnv", "LinearBeta", "MapSpec", "SE2Expert", "SE2ExpertPolicy", "SE2LatticeExpert", "SE2NavEnv", "SVMResult", "__version__", "astar", "collect_vc_dataset", "estimate_vc", "eval_set", "evaluate", "extrapolation_set", "interpolation_set", "linear_svm", "load_policy", "make_policy", "map_set", "min_enclosing_ball", "save_checkpoint"]
