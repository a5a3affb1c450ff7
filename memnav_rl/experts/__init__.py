"""memnav_rl.experts."""
