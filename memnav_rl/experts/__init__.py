"""memnav_rl.experts: the paper's A* expert (§III) — occupancy-grid mapping, A*, the Transform."""

from memnav_rl.experts.astar import ACTION_DELTAS, astar, path_actions
from memnav_rl.experts.expert import AStarExpert, ExpertPolicy
from memnav_rl.experts.occupancy import FREE, OCCUPIED, UNKNOWN, update_occupancy
from memnav_rl.experts.planner import UNREACHABLE_ACTION, IncrementalPlanner
from memnav_rl.experts.se2_expert import SE2Expert, SE2ExpertPolicy
from memnav_rl.experts.se2_lattice import SE2LatticeExpert, lattice_plan
from memnav_rl.experts.wavefront import WavefrontPlanner, wavefront_distance

__all__ = [
    "ACTION_DELTAS",
    "FREE",
    "OCCUPIED",
    "UNKNOWN",
    "UNREACHABLE_ACTION",
    "AStarExpert",
    "ExpertPolicy",
    "IncrementalPlanner",
    "SE2Expert",
    "SE2ExpertPolicy",
    "SE2LatticeExpert",
    "WavefrontPlanner",
    "astar",
    "lattice_plan",
    "path_actions",
    "update_occupancy",
    "wavefront_distance",
]
