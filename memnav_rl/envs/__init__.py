"""memnav_rl.envs: the paper's grid world (§III, §VI-A) — maps, lidar, the batched TorchRL
env, its Gymnasium face (registered on import) and rendering."""

from memnav_rl.envs.gridnav import FLOAT_DTYPES, GridNavEnv
from memnav_rl.envs.gym import GYM_IDS, GridNavGymEnv, register_envs
from memnav_rl.envs.lidar import (
    MAX_RANGE,
    NUM_BEAMS,
    BeamTable,
    beam_angles,
    beam_table,
    lidar_scan,
)
from memnav_rl.envs.maps import KINDS, MAP_SETS, ORIENTATIONS, MapSpec, map_set
from memnav_rl.envs.render import COLORS, frame_ansi, render_frame, rollout_frames, save_frames
from memnav_rl.envs.se2 import SE2NavEnv
from memnav_rl.envs.se2_gym import SE2_GYM_IDS, SE2NavGymEnv, register_se2_envs, render_se2_frame

register_envs()
register_se2_envs()

__all__ = [
    "COLORS",
    "FLOAT_DTYPES",
    "GYM_IDS",
    "KINDS",
    "MAP_SETS",
    "MAX_RANGE",
    "NUM_BEAMS",
    "ORIENTATIONS",
    "SE2_GYM_IDS",
    "BeamTable",
    "GridNavEnv",
    "GridNavGymEnv",
    "MapSpec",
    "SE2NavEnv",
    "SE2NavGymEnv",
    "beam_angles",
    "beam_table",
    "frame_ansi",
    "lidar_scan",
    "map_set",
    "register_envs",
    "register_se2_envs",
    "render_frame",
    "render_se2_frame",
    "rollout_frames",
    "save_frames",
]
