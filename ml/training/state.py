"""What a running training carries from epoch to epoch, and what a checkpoint restores."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn


@dataclass
class TrainState:
    """Everything a checkpoint restores. ``epoch`` counts completed epochs."""

    model: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: Any = None
    epoch: int = 0
    history: list[dict[str, Any]] = field(default_factory=list)
    config: dict[str, Any] = field(default_factory=dict)
    # Trainer-specific tensors or plain data to carry across a resume.
    extra: dict[str, Any] = field(default_factory=dict)
    # Wall time of earlier sessions of a resumed run.
    elapsed_s: float = 0.0
    # Not stored in checkpoints: the epoch this session resumed after (None: it started
    # at epoch 0), and how many epochs this session itself ran.
    resumed_after: int | None = None
    session_epochs: int = 0
