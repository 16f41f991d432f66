"""The training photos' feature summary a finished bundle keeps (see ml.novelty).

The photos go through the finished model the way prediction will send them (the same
decoding, resizing and inference path), so a new photo's distance is measured against
distances of the same kind.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ml.bundle import ModelBundle
from ml.errors import SeagrassError
from ml.novelty import spread_indices, summarise_embeddings
from ml.predictor import Predictor


def training_feature_summary(
    bundle: ModelBundle, paths: Sequence[Path], device: torch.device | str
) -> dict[str, Any] | None:
    """The summary of (an even spread of) ``paths``; None with fewer than 3 photos read."""
    chosen = [paths[i] for i in spread_indices(len(paths))]
    if len(chosen) < 3:
        return None
    predictor = Predictor([bundle], device=device, precision="fp32", flips=False)
    embeddings: list[np.ndarray] = []
    for path in chosen:
        try:
            _, per_model = predictor.model_outputs(predictor.load(path))
        except SeagrassError:
            continue  # a photo that cannot be read now was skipped by training too
        embeddings.append(next(iter(per_model.values())))
    if len(embeddings) < 3:
        return None
    return summarise_embeddings(np.stack(embeddings))
