"""REST inference: synchronous ``POST /api/v1/predict`` and batch prediction jobs."""
