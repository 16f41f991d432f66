"""Celery tasks: one per job kind, each a thin call into the app's job functions."""
