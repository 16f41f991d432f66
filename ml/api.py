"""The library's front door: make a model, train each kind, load, predict, score.

In the manner of ``timm.create_model`` and ``open_clip.create_model_and_transforms``:
one call gives a ready model bundle (network, classes, grid, input size and
normalisation together), and every kind of ``ml.kinds`` trains through one function.
``ml`` re-exports these names.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from ml.bundle import ModelBundle, load_bundle, new_bundle
from ml.classes import DEFAULT_CLASSES
from ml.errors import SeagrassError
from ml.image_prediction import ImagePrediction
from ml.imageio import ImageSource
from ml.kinds import get_kind
from ml.models import BACKBONES, IMAGENET, load_encoder_weights, load_imagenet_weights
from ml.options import DEFAULT_BACKBONE, DEFAULT_INIT
from ml.predictor import Predictor
from ml.training.seaclip import train_seaclip
from ml.training.seafeats import train_seafeats
from ml.training.simclr import train_simclr

# The trainer of each kind that has one; SeaCLIP's also needs ``pseudo_labels``.
TRAINERS: dict[str, Callable[..., Any]] = {
    "seafeats": train_seafeats,
    "seaclip": train_seaclip,
    "simclr": train_simclr,
}


def list_backbones() -> list[str]:
    return sorted(BACKBONES)


def create_model(
    kind: str = "seafeats",
    classes: Sequence[str] = DEFAULT_CLASSES,
    *,
    backbone: str = DEFAULT_BACKBONE,
    pretrained: str | Path | None = DEFAULT_INIT,
    rows: int = 5,
    cols: int = 8,
    patch_size: int | None = 64,
) -> ModelBundle:
    """An untrained bundle of ``kind`` (seafeats or seaclip) for ``classes``, background
    first. ``pretrained``: "imagenet" (the backbone's packaged weights), None or
    "random", or an encoder file (SimCLR's, or ImageNet weights)."""
    spec = get_kind(kind)
    if spec.artefact != "bundle":
        raise SeagrassError(
            f"kind {kind!r} is not one model: create seafeats or seaclip models "
            f"({spec.description})"
        )
    bundle = new_bundle(
        kind,
        list(classes),
        rows=rows,
        cols=cols,
        patch_size=patch_size,
        backbone=backbone,
        provenance={"trained": False, "init": str(pretrained)},
    )
    if pretrained == IMAGENET:
        load_imagenet_weights(bundle.model)
    elif pretrained not in (None, "random"):
        load_encoder_weights(bundle.model, pretrained)
    return bundle


def train(kind: str, data_dir: str | Path, *, out: str | Path, **options: Any) -> Any:
    """Train ``kind`` on ``data_dir`` (``DIR/<Class>/`` images) and save it to ``out``:
    the kind's trainer with ``config=`` and its other arguments. Returns the trained
    bundle (an encoder payload for simclr)."""
    trainer = TRAINERS.get(get_kind(kind).name)
    if trainer is None:
        raise SeagrassError(
            f"kind {kind!r} is not trained alone; train {sorted(TRAINERS)} and combine them"
        )
    return trainer(data_dir, out=out, **options)


def predict(
    models: Sequence[ModelBundle | str | Path],
    images: Iterable[ImageSource],
    **options: Any,
) -> list[ImagePrediction]:
    """Predictions for ``images`` (paths, bytes or decoded images) by one model or the
    ensemble of several; ``options`` go to :class:`ml.predictor.Predictor`."""
    bundles = [m if isinstance(m, ModelBundle) else load_bundle(m) for m in models]
    predictor = Predictor(bundles, **options)
    return [predictor.predict(image) for image in images]
