"""Combine several models' logits per patch (the paper's ensemble).

Models trained differently produce logits on different scales (SeaFeats' are often
much larger than SeaCLIP's), so averaging raw logits would let one model dominate.
Each model's logits are standardised per patch first, then averaged, then softmaxed.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

# A model whose logits are all equal for a patch has no opinion there; dividing by a
# floor instead of 0 keeps its standardised logits at 0 rather than NaN.
STD_FLOOR = 1e-6


def standardise_logits(logits: torch.Tensor) -> torch.Tensor:
    """(N, C) logits -> zero mean, unit std over the classes of each row (in fp32)."""
    if logits.ndim != 2:
        raise ValueError(f"logits must be (N, C), got shape {tuple(logits.shape)}")
    values = logits.float()
    centred = values - values.mean(dim=1, keepdim=True)
    std = values.std(dim=1, keepdim=True, unbiased=False)
    return centred / std.clamp_min(STD_FLOOR)


def ensemble_logits(logits: Sequence[torch.Tensor]) -> torch.Tensor:
    """Per-patch class probabilities (N, C) from any number of models' (N, C) logits."""
    if len(logits) == 0:
        raise ValueError("an ensemble needs at least one model's logits")
    shape = tuple(logits[0].shape)
    for item in logits:
        if tuple(item.shape) != shape:
            raise ValueError(
                f"all models must give logits of the same shape, got {shape} and "
                f"{tuple(item.shape)}"
            )
    stacked = torch.stack([standardise_logits(item) for item in logits])
    return torch.softmax(stacked.mean(dim=0), dim=1)
