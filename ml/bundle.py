"""Model bundle: one file with the weights and everything needed to use them.

The file is a ``torch.save`` of plain Python data and tensors, so it loads with
``torch.load(weights_only=True)`` and never executes code from the file.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, Any, Literal, cast

import torch

from ml.errors import BundleError, DiskFull
from ml.grid import validate_grid
from ml.kinds import BUNDLE_KINDS, get_kind
from ml.models import BACKBONES, IMAGENET_MEAN, IMAGENET_STD, PAPER_BACKBONE, PatchClassifier
from ml.options import INFERENCE_PATHS, LEGACY_BACKBONE

FORMAT_VERSION = 1
InferencePath = Literal["patch", "whole"]


@dataclass
class BundleMeta:
    """What a bundle says about its model, besides the weights."""

    kind: str
    classes: list[str]
    rows: int
    cols: int
    # Side in pixels each cell is resized to; None means native resolution.
    patch_size: int | None
    inference_path: str
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    provenance: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    format_version: int = FORMAT_VERSION
    # The encoder family (ml.models.BACKBONES); bundles written before it are ResNet-18.
    backbone: str = LEGACY_BACKBONE
    # The training photos' feature summary (ml.novelty); None in bundles written before.
    features: dict[str, Any] | None = None

    def validate(self) -> None:
        if self.kind not in BUNDLE_KINDS:
            raise BundleError(f"unknown model kind {self.kind!r}; expected one of {BUNDLE_KINDS}")
        if self.inference_path not in INFERENCE_PATHS:
            raise BundleError(
                f"unknown inference path {self.inference_path!r}; expected {INFERENCE_PATHS}"
            )
        if len(self.classes) < 2 or len(set(self.classes)) != len(self.classes):
            raise BundleError(f"class list must hold at least 2 distinct names: {self.classes}")
        validate_grid(self.rows, self.cols)
        if self.patch_size is not None and self.patch_size < 32:
            raise BundleError(f"patch size must be at least 32 px, got {self.patch_size}")
        if self.backbone not in BACKBONES:
            raise BundleError(
                f"unknown backbone {self.backbone!r}; expected one of {sorted(BACKBONES)}"
            )


@dataclass
class ModelBundle:
    meta: BundleMeta
    model: PatchClassifier


def new_bundle(
    kind: str,
    classes: list[str],
    *,
    rows: int = 5,
    cols: int = 8,
    patch_size: int | None = 224,
    inference_path: str | None = None,
    provenance: dict[str, Any] | None = None,
    backbone: str = PAPER_BACKBONE,
) -> ModelBundle:
    """An untrained (randomly initialised) bundle."""
    meta = BundleMeta(
        kind=kind,
        classes=list(classes),
        rows=rows,
        cols=cols,
        patch_size=patch_size,
        inference_path=inference_path or _default_inference_path(kind),
        provenance=dict(provenance or {"trained": False}),
        backbone=backbone,
    )
    meta.validate()
    return ModelBundle(meta=meta, model=PatchClassifier(len(classes), backbone=backbone))


def _default_inference_path(kind: str) -> str:
    """SeaFeats is trained on whole images, SeaCLIP on cropped patches (as in the paper)."""
    spec = get_kind(kind) if kind in BUNDLE_KINDS else None
    return spec.inference_path if spec is not None and spec.inference_path else "patch"


def save_bundle(bundle: ModelBundle, path: str | Path) -> str:
    """Write atomically (temporary file, fsync, rename); return the file's SHA-256."""
    bundle.meta.validate()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = asdict(bundle.meta)
    meta["mean"], meta["std"] = list(meta["mean"]), list(meta["std"])
    payload = {
        "format": "seagrass-bundle",
        "meta": meta,
        "state_dict": {k: v.detach().cpu() for k, v in bundle.model.state_dict().items()},
    }
    atomic_torch_save(payload, path)
    return file_sha256(path)


class _WriteErrors:
    """A file for torch.save that remembers the OS errors of its writes: torch's zip
    writer turns them into an unhelpful RuntimeError ("unexpected pos ...")."""

    def __init__(self, handle: Any) -> None:
        self.handle = handle
        self.error: OSError | None = None

    def write(self, data: Any) -> int:
        try:
            return int(self.handle.write(data))
        except OSError as exc:
            self.error = self.error or exc
            raise

    def flush(self) -> None:
        self.handle.flush()


_DISK_FULL = (errno.ENOSPC, errno.EDQUOT)


def _disk_full(path: Path) -> DiskFull:
    return DiskFull(
        f"no space left on the disk to write {path.name}; free some space and run it again"
    )


def atomic_torch_save(payload: Any, path: str | Path) -> None:
    """torch.save to a temporary file, fsync, then rename: the path is never half-written.
    A full disk raises DiskFull, and nothing is left behind."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    writes: _WriteErrors | None = None
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        if exc.errno in _DISK_FULL:
            raise _disk_full(path) from exc
        raise
    try:
        with os.fdopen(fd, "wb") as handle:
            writes = _WriteErrors(handle)
            torch.save(payload, cast(IO[bytes], writes))
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, path)
    except BaseException as exc:
        Path(tmp_name).unlink(missing_ok=True)
        cause = writes.error if writes is not None and writes.error is not None else exc
        if isinstance(cause, OSError) and cause.errno in _DISK_FULL:
            raise _disk_full(path) from exc
        raise
    with contextlib.suppress(OSError):  # make the rename itself durable where possible
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)


def file_sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def load_bundle(
    path: str | Path,
    *,
    expected_classes: list[str] | None = None,
    map_location: str | torch.device = "cpu",
) -> ModelBundle:
    """Read a bundle; raise BundleError with a clear reason when it cannot be used."""
    path = Path(path)
    if not path.is_file():
        raise BundleError(f"model file not found: {path}")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # zip errors, pickle errors, EOF: all mean "corrupt"
        raise BundleError(f"{path} is not a readable model bundle ({type(exc).__name__})") from exc
    if not isinstance(payload, dict) or payload.get("format") != "seagrass-bundle":
        raise BundleError(f"{path} is not a seagrass model bundle")
    raw_meta = payload.get("meta")
    if not isinstance(raw_meta, dict):
        raise BundleError(f"{path} has no metadata")
    version = raw_meta.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise BundleError(
            f"{path} uses bundle format {version}, newer than this version of seagrass "
            f"understands ({FORMAT_VERSION}); upgrade seagrass to use it"
        )
    try:
        meta = BundleMeta(**raw_meta)
        meta.mean = tuple(meta.mean)  # type: ignore[assignment]
        meta.std = tuple(meta.std)  # type: ignore[assignment]
    except TypeError as exc:
        raise BundleError(f"{path} has unexpected metadata: {exc}") from exc
    meta.validate()
    if expected_classes is not None and list(expected_classes) != meta.classes:
        raise BundleError(
            f"{path} was trained for classes {meta.classes}, "
            f"but the project uses {list(expected_classes)}"
        )
    model = PatchClassifier(len(meta.classes), backbone=meta.backbone)
    try:
        model.load_state_dict(payload["state_dict"])
    except (KeyError, RuntimeError) as exc:
        raise BundleError(f"{path} holds weights that do not fit its metadata: {exc}") from exc
    model.eval()
    return ModelBundle(meta=meta, model=model)
