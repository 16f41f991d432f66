"""Weights files the installation tests install: real formats, tiny where possible."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torchvision.models import resnet18

from tests.support.tiny_clip import build_tiny_clip


@pytest.fixture(scope="session")
def resnet18_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A torchvision ResNet-18 state dict (random weights, the real layout)."""
    path = tmp_path_factory.mktemp("resnet") / "resnet18-test.pth"
    torch.manual_seed(0)
    torch.save(resnet18(weights=None).state_dict(), path)
    return path


@pytest.fixture(scope="session")
def tiny_clip_files(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(model config JSON, checkpoint) of a very small open_clip, as a lab might carry in."""
    tiny = build_tiny_clip(tmp_path_factory.mktemp("tinyclip"))
    return tiny.config, tiny.checkpoint
