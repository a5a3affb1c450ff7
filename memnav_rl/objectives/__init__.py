"""memnav_rl.objectives."""
