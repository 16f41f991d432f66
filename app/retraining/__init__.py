"""Retraining policy, the held-out split, and automatic model choice (issue 7)."""
