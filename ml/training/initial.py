"""The model a training starts from: random, ImageNet, an encoder file or a bundle."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ml.bundle import file_sha256, load_bundle
from ml.errors import BundleError, TrainingError
from ml.models import IMAGENET, PatchClassifier, create_model, load_encoder_weights


def initial_model(
    init: str | Path, classes: Sequence[str], backbone: str
) -> tuple[PatchClassifier, dict[str, Any]]:
    """The starting model for ``init`` and a record of where it came from.

    ``init``: "random" or "imagenet" (the backbone's packaged ImageNet weights), a
    seagrass bundle (all weights; only the encoder when its classes differ) or an
    encoder file (an ImageNet state dict or a SimCLR encoder). A bundle brings its own
    backbone; ``backbone`` applies to everything else.
    """
    if str(init) in ("random", IMAGENET):
        try:
            model = create_model(
                len(classes), backbone=backbone, encoder_weights=None if init == "random" else init
            )
        except BundleError as exc:
            raise TrainingError(f"init {init!r}: {exc}") from exc
        return model, {"init": str(init), "backbone": backbone}
    path = Path(init)
    if not path.is_file():
        raise TrainingError(
            f"init must be 'random', 'imagenet', an encoder file or a bundle; not found: {path}"
        )
    info: dict[str, Any] = {"init": str(path), "init_sha256": file_sha256(path)}
    try:
        bundle = load_bundle(path)
    except BundleError:
        bundle = None
    if bundle is not None:
        model = create_model(len(classes), backbone=bundle.meta.backbone)
        if bundle.meta.classes == list(classes):
            model.load_state_dict(bundle.model.state_dict())
            info["init_kind"] = f"bundle:{bundle.meta.kind}"
        else:
            model.encoder.load_state_dict(bundle.model.encoder.state_dict())
            info["init_kind"] = f"bundle-encoder:{bundle.meta.kind}"
        info["backbone"] = model.backbone
        return model, info
    model = create_model(len(classes), backbone=backbone)
    try:
        load_encoder_weights(model, path)
    except BundleError as exc:
        raise TrainingError(
            f"init {str(path)!r} is not a readable encoder or bundle for {backbone}: "
            f"{str(exc).splitlines()[0]}"
        ) from exc
    info.update(init_kind="encoder", backbone=backbone)
    return model, info
