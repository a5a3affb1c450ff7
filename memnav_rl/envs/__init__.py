"""memnav_rl.envs: the paper's grid world (§III, §VI-A) — maps, lidar, the batched TorchRL env."""

from memnav_rl.envs.gridnav import GridNavEnv
from memnav_rl.envs.lidar import (
    MAX_RANGE,
    NUM_BEAMS,
    BeamTable,
    beam_angles,
    beam_table,
    lidar_scan,
)
from memnav_rl.envs.maps import KINDS, MAP_SETS, ORIENTATIONS, MapSpec, map_set

__all__ = [
    "KINDS",
    "MAP_SETS",
    "MAX_RANGE",
    "NUM_BEAMS",
    "ORIENTATIONS",
    "BeamTable",
    "GridNavEnv",
    "MapSpec",
    "beam_angles",
    "beam_table",
    "lidar_scan",
    "map_set",
]
