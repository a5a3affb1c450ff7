"""memnav_rl.trainers."""
