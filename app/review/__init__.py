"""Review queue (active learning) and the pseudo-label confusion matrix."""
