"""Typed settings of the trainers: what a run learns with, checked before any work.

``train_seafeats``, ``train_seaclip`` and ``train_simclr`` take one of these as
``config`` (the CLI and the service's jobs build them); keyword arguments named like a
field override it, so ``train_seafeats(data, out=..., epochs=3)`` works from a notebook.
What a run reads and where it reports (data folders, reviewed cells, validation set,
device, threads, progress) stay arguments of the trainer; where its weights start
(``init``, or a bundle to fine-tune) is a setting. Errors name the field.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

from ml.errors import SeagrassError, TrainingError
from ml.grid import validate_grid
from ml.models import BACKBONES, DEFAULT_BACKBONE
from ml.options import (
    AUGMENTATIONS,
    DEFAULT_INIT,
    LABEL_FEATURES,
    SEAFEATS_BATCH_SIZE,
    SEAFEATS_EPOCHS,
    SEAFEATS_INIT,
    SEAFEATS_LABEL_FEATURES,
    SEAFEATS_LR,
    SEAFEATS_PATCH_SIZE,
    SEAFEATS_REFINE_ROUNDS,
    SEAFEATS_TAG_RULE,
    TAG_RULES,
)


class ConfigError(TrainingError):
    """A trainer setting is out of range or unknown; the message names the field."""


def _positive(name: str, value: float | None) -> None:
    if value is not None and not (value > 0 and math.isfinite(value)):
        raise ConfigError(f"{name} must be a positive number, got {value}")


def _at_least(name: str, value: int | None, low: int, unit: str = "") -> None:
    if value is not None and value < low:
        raise ConfigError(f"{name} must be at least {low}{unit}, got {value}")


@dataclass(frozen=True)
class TrainConfig:
    """What every trainer shares: the network, the grid and the random seed."""

    backbone: str = DEFAULT_BACKBONE
    rows: int = 5
    cols: int = 8
    seed: int = 0
    epochs: int = 10
    lr: float = 1e-4
    batch_size: int = 32

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ConfigError(f"backbone must be one of {sorted(BACKBONES)}, got {self.backbone!r}")
        try:
            validate_grid(self.rows, self.cols)
        except SeagrassError as exc:
            raise ConfigError(f"rows, cols: {exc}") from None
        _at_least("epochs", self.epochs, 1)
        _at_least("batch_size", self.batch_size, 1)
        _positive("lr", self.lr)

    def record(self) -> dict[str, Any]:
        """The settings as plain JSON values, for a bundle's provenance."""
        values = dataclasses.asdict(self)
        return {k: str(v) if isinstance(v, Path) else v for k, v in values.items()}


@dataclass(frozen=True)
class ClassifierConfig(TrainConfig):
    """SeaFeats' and SeaCLIP's shared settings.

    ``init``: "random", "imagenet" (the backbone's packaged ImageNet weights), an encoder
    file (SimCLR's, or ImageNet weights) or a bundle (which brings its own backbone).
    ``resume_from``: a trained bundle to fine-tune instead (its weights and class list).
    ``augment``: one of ``ml.options.AUGMENTATIONS``; None means "flip", or "strong"
    when fine-tuning a bundle. ``reviewed_weight``: how many pseudo-labelled cells one
    reviewed cell counts for in the loss.
    """

    init: str | Path = DEFAULT_INIT
    resume_from: str | Path | None = None
    classes: Sequence[str] | None = None
    class_weights: str | Sequence[float] | None = None
    augment: str | None = None
    reviewed_weight: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        _positive("reviewed_weight", self.reviewed_weight)
        if self.augment is not None and self.augment not in AUGMENTATIONS:
            raise ConfigError(
                f"augment must be one of {', '.join(AUGMENTATIONS)}, got {self.augment!r}"
            )
        if self.classes is not None and len(self.classes) < 2:
            raise ConfigError(f"classes must name at least 2 classes, got {list(self.classes)}")

    def augmentation(self) -> str:
        return self.augment or ("strong" if self.resume_from is not None else "flip")


@dataclass(frozen=True)
class SeaFeatsConfig(ClassifierConfig):
    """SeaFeats' recipe (``ml.options.SEAFEATS_*``).

    ``threshold`` None compares templates only; a number also marks a cell background
    when its cosine to the background template exceeds it (needs a pretrained encoder).
    ``encoder_lr`` (None: ``min(lr, 1e-4)``) is the encoder's rate, ``lr`` the head's.
    ``label_features`` "patch" encodes each cell alone for the templates, "whole" pools
    the whole-image pass (the paper's way). ``online_labels`` pseudo-labels each batch
    from its own training-mode features. ``review_prior`` lets reviewed cells sharpen the
    templates too. ``refine_rounds`` (0: the paper's image-level templates) rebuilds the
    templates from the cells each label claims, at most that many times per epoch.
    ``tag_rule`` "every" makes every seagrass cell of an image its tag's class; "present"
    lets a cell take another seagrass class whose template it matches better.
    ``freeze_encoder`` trains the head alone (the encoder keeps its weights and its
    normalisation statistics), for quick fine-tunes of a trained model.
    """

    init: str | Path = SEAFEATS_INIT
    epochs: int = SEAFEATS_EPOCHS
    lr: float = SEAFEATS_LR
    batch_size: int = SEAFEATS_BATCH_SIZE
    patch_size: int | None = SEAFEATS_PATCH_SIZE
    threshold: float | None = None
    encoder_lr: float | None = None
    label_features: str = SEAFEATS_LABEL_FEATURES
    online_labels: bool = False
    review_prior: float | None = None
    refine_rounds: int = SEAFEATS_REFINE_ROUNDS
    tag_rule: str = SEAFEATS_TAG_RULE
    freeze_encoder: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        _at_least("patch_size", self.patch_size, 32, " px")
        _at_least("refine_rounds", self.refine_rounds, 0)
        _positive("encoder_lr", self.encoder_lr)
        _positive("review_prior", self.review_prior)
        if self.threshold is not None and not -1.0 <= self.threshold <= 1.0:
            raise ConfigError(f"threshold is a cosine similarity in [-1, 1], got {self.threshold}")
        if self.label_features not in LABEL_FEATURES:
            raise ConfigError(f"label_features must be whole or patch, got {self.label_features!r}")
        if self.tag_rule not in TAG_RULES:
            raise ConfigError(
                f"tag_rule must be one of {', '.join(TAG_RULES)}, got {self.tag_rule!r}"
            )
        if self.label_features == "patch" and self.patch_size is None:
            raise ConfigError('label_features "patch" needs a fixed patch_size')


@dataclass(frozen=True)
class SeaClipConfig(ClassifierConfig):
    """SeaCLIP's settings: batches of patches, each cell classified alone."""

    patch_size: int = 64

    def __post_init__(self) -> None:
        super().__post_init__()
        _at_least("patch_size", self.patch_size, 32, " px")


@dataclass(frozen=True)
class SimCLRConfig(TrainConfig):
    """SimCLR's contrastive pretext: two augmented views of every grid patch."""

    epochs: int = 20
    lr: float = 1e-3
    batch_size: int = 64
    patch_size: int = 64
    crop_size: int | None = None
    # Colour jitter strength of the views (0 turns it off; at most 1).
    colour_jitter: float = 0.4
    temperature: float = 0.07
    weight_decay: float = 1e-6

    def __post_init__(self) -> None:
        super().__post_init__()
        _at_least("batch_size", self.batch_size, 2)
        _at_least("patch_size", self.patch_size, 32, " px")
        _at_least("crop_size", self.crop_size, 32, " px")
        if not 0 <= self.colour_jitter <= 1:
            raise ConfigError(f"colour_jitter must be between 0 and 1, got {self.colour_jitter}")
        _positive("temperature", self.temperature)
        if self.weight_decay < 0:
            raise ConfigError(f"weight_decay must not be negative, got {self.weight_decay}")


Config = TypeVar("Config", bound=TrainConfig)


def with_overrides(default: type[Config], config: Config | None, options: dict[str, Any]) -> Config:
    """``config`` (or the defaults) with ``options`` laid over it; unknown names are an
    error that lists the known ones."""
    base = config if config is not None else default()
    if not isinstance(base, default):
        raise ConfigError(f"config must be a {default.__name__}, got {type(base).__name__}")
    known = {f.name for f in dataclasses.fields(default)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ConfigError(f"unknown {default.__name__} field(s) {unknown}; known: {sorted(known)}")
    return dataclasses.replace(base, **options) if options else base


# A validation set: a folder of images and the cells CSV that labels them.
Validation = tuple[str | Path, str | Path]


def validation_files(validation: Validation | None) -> tuple[Path, Path] | None:
    """``validation`` as (images folder, cells CSV) paths; None: no validation."""
    if validation is None:
        return None
    if isinstance(validation, str | Path) or len(validation) != 2:
        raise TrainingError(f"validation is (images folder, cells CSV), got {validation!r}")
    images, labels = validation
    return Path(images), Path(labels)
