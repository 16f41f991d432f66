"""Pure PyTorch library for weakly supervised coarse seagrass segmentation.

Nothing here imports the web service or the job queue: it installs without them
(``pip install .``; the service is the ``service`` extra) and works from a notebook::

    import ml
    survey = ml.make_survey("demo", images=8, rows=2, cols=2, cell_size=(32, 32))
    bundle = ml.train_seafeats(survey.root, out="seafeats.pt", rows=2, cols=2, epochs=2)
    predictions = ml.predict([bundle], ["demo/images/Ferny/img_0001.png"])

The names below load their modules on first use, so ``import ml`` (and the CLI's
``--help``) stays light until torch is needed.
"""

# ruff: noqa: F401 (the TYPE_CHECKING imports tell type checkers what __getattr__ gives)
from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ml.api import create_model, list_backbones, predict, train
    from ml.bundle import ModelBundle, load_bundle, save_bundle
    from ml.errors import BundleError, SeagrassError, TrainingCancelled, TrainingError
    from ml.evaluate import score_images, score_naive
    from ml.image_prediction import ImagePrediction
    from ml.kinds import get_kind, list_kinds
    from ml.metrics import (
        Report,
        classification_report,
        confusion_matrix,
        cover_error,
        percent_cover,
    )
    from ml.predictor import Predictor
    from ml.synthetic import make_survey
    from ml.training.config import SeaClipConfig, SeaFeatsConfig, SimCLRConfig
    from ml.training.progress import Progress
    from ml.training.seaclip import train_seaclip
    from ml.training.seafeats import train_seafeats
    from ml.training.simclr import train_simclr

# Public name -> the module that defines it.
_EXPORTS: dict[str, str] = {
    "create_model": "ml.api",
    "list_backbones": "ml.api",
    "predict": "ml.api",
    "train": "ml.api",
    "ModelBundle": "ml.bundle",
    "load_bundle": "ml.bundle",
    "save_bundle": "ml.bundle",
    "BundleError": "ml.errors",
    "SeagrassError": "ml.errors",
    "score_images": "ml.evaluate",
    "score_naive": "ml.evaluate",
    "get_kind": "ml.kinds",
    "list_kinds": "ml.kinds",
    "Report": "ml.metrics",
    "classification_report": "ml.metrics",
    "confusion_matrix": "ml.metrics",
    "cover_error": "ml.metrics",
    "percent_cover": "ml.metrics",
    "Predictor": "ml.predictor",
    "ImagePrediction": "ml.image_prediction",
    "make_survey": "ml.synthetic",
    "Progress": "ml.training.progress",
    "TrainingCancelled": "ml.errors",
    "TrainingError": "ml.errors",
    "SeaClipConfig": "ml.training.config",
    "SeaFeatsConfig": "ml.training.config",
    "SimCLRConfig": "ml.training.config",
    "train_seaclip": "ml.training.seaclip",
    "train_seafeats": "ml.training.seafeats",
    "train_simclr": "ml.training.simclr",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'ml' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
