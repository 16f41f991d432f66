"""Which model versions answer for a project, and the one predictor cache."""
