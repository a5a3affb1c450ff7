"""memnav_rl.modules."""
