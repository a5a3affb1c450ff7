"""memnav_rl.evaluation."""
