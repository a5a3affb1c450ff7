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

register_envs()

__all__ = [
    "COLORS",
    "FLOAT_DTYPES",
    "GYM_IDS",
    "KINDS",
    "MAP_SETS",
    "MAX_RANGE",
    "NUM_BEAMS",
    "ORIENTATIONS",
    "BeamTable",
    "GridNavEnv",
    "GridNavGymEnv",
    "MapSpec",
    "SE2NavEnv",
    "beam_angles",
    "beam_table",
    "frame_ansi",
    "lidar_scan",
    "map_set",
    "register_envs",
    "render_frame",
    "rollout_frames",
    "save_frames",
]
