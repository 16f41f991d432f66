"""Celery application and tasks (pseudo-label, pretrain, train, predict, evaluate).

Placeholder: the workers arrive with their own issue. Nothing here runs jobs yet.
"""
