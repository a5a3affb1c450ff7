"""memnav_rl.envs."""
