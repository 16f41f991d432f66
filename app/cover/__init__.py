"""Survey-grade cover: per level, with intervals and the model's errors corrected."""
