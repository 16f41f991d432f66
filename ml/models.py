"""The patch classifier of the paper: a ResNet-18 encoder and a small MLP head.

Two ways to classify the cells of a grid, which are *not* numerically equal because
receptive fields cross cell borders:

* per patch (``forward``): each cell is cropped, resized and classified alone; this is
  how SeaCLIP is trained.
* whole image (``forward_grid``): the image goes through the encoder once and the
  layer-4 feature map is average-pooled per grid cell; this is how SeaFeats is trained.

A bundle records which path its model was trained with, and prediction uses that one.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn
from torchvision.models import resnet18

from ml.errors import BundleError

FEATURE_DIM = 512
HEAD_DROPOUT = 0.15


class PatchClassifier(nn.Module):
    """ResNet-18 trunk (no pooling, no fc) followed by Linear-ReLU-Dropout-Linear."""

    def __init__(self, num_classes: int, dropout: float = HEAD_DROPOUT) -> None:
        super().__init__()
        if num_classes < 2:
            raise ValueError(f"a classifier needs at least 2 classes, got {num_classes}")
        trunk = resnet18(weights=None)
        self.encoder = nn.Sequential(
            trunk.conv1,
            trunk.bn1,
            trunk.relu,
            trunk.maxpool,
            trunk.layer1,
            trunk.layer2,
            trunk.layer3,
            trunk.layer4,
        )
        self.head = nn.Sequential(
            nn.Linear(FEATURE_DIM, FEATURE_DIM),
            nn.ReLU(inplace=True),
            nn.Dropout(dropout),
            nn.Linear(FEATURE_DIM, num_classes),
        )
        self.num_classes = num_classes

    def feature_map(self, images: torch.Tensor) -> torch.Tensor:
        """Layer-4 features, (B, 512, H/32, W/32)."""
        return self.encoder(images)

    def patch_features(self, patches: torch.Tensor) -> torch.Tensor:
        """One globally pooled feature vector per patch, (B, 512)."""
        return self.feature_map(patches).mean(dim=(2, 3))

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        """Logits per patch, (B, C), for patches cropped and classified alone."""
        return self.head(self.patch_features(patches))

    def grid_features(self, images: torch.Tensor, rows: int, cols: int) -> torch.Tensor:
        """Whole-image features pooled per grid cell, (B, rows, cols, 512)."""
        pooled = F.adaptive_avg_pool2d(self.feature_map(images), (rows, cols))
        return pooled.permute(0, 2, 3, 1)

    def forward_grid(self, images: torch.Tensor, rows: int, cols: int) -> torch.Tensor:
        """Logits per grid cell from one whole-image pass, (B, rows, cols, C)."""
        return self.head(self.grid_features(images, rows, cols))


def create_model(num_classes: int, *, encoder_weights: str | Path | None = None) -> PatchClassifier:
    """A new classifier; ``encoder_weights`` optionally initialises the encoder.

    ``encoder_weights`` is a local file: a torchvision ResNet-18 state dict (for an
    ImageNet init; nothing is downloaded) or an encoder saved by SimCLR pretraining.
    """
    model = PatchClassifier(num_classes)
    if encoder_weights is not None:
        load_encoder_weights(model, encoder_weights)
    return model


def load_encoder_weights(model: PatchClassifier, path: str | Path) -> None:
    """Load encoder weights from a local file into ``model.encoder``."""
    path = Path(path)
    if not path.is_file():
        raise BundleError(f"encoder weights not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a corrupt file
        raise BundleError(f"cannot read encoder weights {path}: {exc}") from exc
    if isinstance(state, dict) and "encoder" in state and isinstance(state["encoder"], dict):
        state = state["encoder"]
    if not isinstance(state, dict):
        raise BundleError(f"{path} does not hold a state dict")
    model.encoder.load_state_dict(_encoder_keys(state))


# torchvision's resnet18 names -> positions in PatchClassifier.encoder (nn.Sequential)
_TORCHVISION_PREFIXES = {
    "conv1.": "0.",
    "bn1.": "1.",
    "layer1.": "4.",
    "layer2.": "5.",
    "layer3.": "6.",
    "layer4.": "7.",
}


def _encoder_keys(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Accept encoder state in our layout or torchvision's (dropping its fc)."""
    if not any(key.startswith("conv1.") for key in state):
        return {key.removeprefix("encoder."): value for key, value in state.items()}
    renamed = {}
    for key, value in state.items():
        for prefix, position in _TORCHVISION_PREFIXES.items():
            if key.startswith(prefix):
                renamed[position + key.removeprefix(prefix)] = value
                break
    return renamed
