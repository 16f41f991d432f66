"""ONNX files of model versions: built from the bundle on the first download, then kept
in storage under a key derived from the bundle's, so later downloads are a file read.

A bundle is immutable (its storage key is its SHA-256), so its ONNX file never goes
stale; bump ``ml.onnx_export.ONNX_FORMAT_VERSION`` when the graph changes and new keys
appear. Exports run one at a time per process: each takes seconds of CPU, and two
requests for the same version must not build it twice.
"""

from __future__ import annotations

import hashlib
import logging
import tempfile
import threading
from dataclasses import dataclass
from pathlib import Path

from app.modelversions.models import ModelKind, ModelVersion
from app.modelversions.service import RegistryError
from app.storage import ObjectNotFound, Storage
from app.storage.base import validate_key
from ml.errors import BundleError
from ml.onnx_export import (
    ONNX_FORMAT_VERSION,
    ExporterMissing,
    OnnxExportError,
    UnsupportedModel,
    export_bundle_file,
)

log = logging.getLogger(__name__)
_export_lock = threading.Lock()


@dataclass(frozen=True)
class OnnxSource:
    """What an export needs of a version, read before the request's session closes."""

    version_id: int
    kind: str
    bundle_key: str | None


def onnx_source(version: ModelVersion) -> OnnxSource:
    """The version's bundle, or 409 for a version with no bundle of its own."""
    if version.kind == ModelKind.ensemble.value:
        raise RegistryError(
            f"model version {version.id} is an ensemble, which has no model file of its "
            "own: download the ONNX files of its members and combine them as docs/onnx.md "
            "describes"
        )
    if not version.file_key:
        raise RegistryError(f"model version {version.id} has no model file")
    return OnnxSource(version.id, version.kind, version.file_key)


def onnx_key(bundle_key: str) -> str:
    """The storage key of the ONNX file made from ``bundle_key`` (64 hex digits)."""
    validate_key(bundle_key)
    name = f"seagrass-onnx\0{bundle_key}\0v{ONNX_FORMAT_VERSION}"
    return hashlib.sha256(name.encode()).hexdigest()


def onnx_file(store: Storage, source: OnnxSource) -> str:
    """The storage key of the version's ONNX file, exporting it the first time."""
    assert source.bundle_key is not None
    key = onnx_key(source.bundle_key)
    if store.exists(key):
        return key
    with _export_lock:
        if not store.exists(key):
            _export(store, source, key)
    return key


def _export(store: Storage, source: OnnxSource, key: str) -> None:
    assert source.bundle_key is not None
    try:
        with (
            store.materialise(source.bundle_key) as bundle_path,
            tempfile.TemporaryDirectory(prefix="seagrass-onnx-", dir=store.scratch_dir) as tmp,
        ):
            out = export_bundle_file(bundle_path, Path(tmp) / "model.onnx")
            with out.open("rb") as handle:
                store.put_stream(handle, key=key)
    except ObjectNotFound:
        raise RegistryError(
            f"model version {source.version_id}'s file is missing from storage", 404
        ) from None
    except BundleError:
        # Its message names the server's file; the client gets the version instead.
        log.exception("model version %s: bundle unreadable for ONNX export", source.version_id)
        raise RegistryError(
            f"model version {source.version_id}'s file is not a readable model bundle", 409
        ) from None
    except UnsupportedModel as exc:
        raise RegistryError(f"model version {source.version_id}: {exc}", 409) from None
    except ExporterMissing as exc:
        raise RegistryError(f"this server cannot export ONNX files: {exc}", 503) from None
    except OnnxExportError:
        log.exception("model version %s: ONNX export failed", source.version_id)
        raise RegistryError(
            f"model version {source.version_id} could not be exported to ONNX; the server's "
            "log says why",
            500,
        ) from None
