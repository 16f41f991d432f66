"""Thumbnail and display-size JPEGs, generated once per source and cached in storage.

A derivative's key is computed from (source key, kind, version), so finding a cached
one is one ``exists`` call, no index to keep consistent. Bump DERIVATIVE_VERSION when
the recipe changes and new keys appear (old files can be swept later). Two processes
racing on the same derivative both write identical bytes through an atomic rename,
so readers always see a whole file; inside one process a per-key lock avoids the
duplicate work.
"""

from __future__ import annotations

import hashlib
import io
import threading
from typing import Literal

from PIL import Image

from app.storage.base import Storage, validate_key
from ml.errors import ImageError
from ml.imageio import load_image, upright_size

DerivativeKind = Literal["thumb", "display"]
DERIVATIVE_VERSION = 1
LONG_SIDE: dict[str, int] = {"thumb": 256, "display": 1600}
JPEG_QUALITY: dict[str, int] = {"thumb": 80, "display": 85}

_locks_guard = threading.Lock()
_locks: dict[str, threading.Lock] = {}


def derivative_key(source_key: str, kind: DerivativeKind) -> str:
    """The deterministic key of ``kind`` for ``source_key`` (64 hex, like content keys)."""
    validate_key(source_key)
    if kind not in LONG_SIDE:
        raise ValueError(f"unknown derivative kind {kind!r}; expected one of {sorted(LONG_SIDE)}")
    name = f"seagrass-derivative\0{source_key}\0{kind}\0v{DERIVATIVE_VERSION}"
    return hashlib.sha256(name.encode()).hexdigest()


def _oriented_size(storage: Storage, key: str) -> tuple[int, int]:
    # Reads the header only, so the draft scale can be chosen before decoding.
    with storage.open(key) as handle:
        try:
            with Image.open(handle) as image:
                return upright_size(image)
        except Exception as exc:  # Pillow raises many types for bad input
            raise ImageError(f"stored object {key}: not a decodable image ({exc})") from exc


def render_derivative(storage: Storage, source_key: str, kind: DerivativeKind) -> bytes:
    """JPEG bytes of ``kind`` for the stored image (EXIF orientation applied, no upscaling)."""
    long_side = LONG_SIDE[kind]
    width, height = _oriented_size(storage, source_key)
    scale = min(1.0, long_side / max(width, height))
    target = (max(1, round(width * scale)), max(1, round(height * scale)))
    path = storage.local_path(source_key)
    if path is not None:
        loaded = load_image(path, reduce_to=target)
    else:
        with storage.open(source_key) as handle:
            loaded = load_image(handle, reduce_to=target)
    image = loaded.image
    if image.size != target:
        image = image.resize(target, Image.Resampling.LANCZOS, reducing_gap=2.0)
    out = io.BytesIO()
    image.save(out, format="JPEG", quality=JPEG_QUALITY[kind], optimize=True)
    return out.getvalue()


def _lock_for(key: str) -> threading.Lock:
    with _locks_guard:
        return _locks.setdefault(key, threading.Lock())


def get_derivative(storage: Storage, key: str, kind: DerivativeKind) -> str:
    """The key of the cached ``kind`` derivative of ``key``, generating it the first time.

    Raises ObjectNotFound when the source is missing and ml.errors.ImageError when it is
    not a decodable image.
    """
    target = derivative_key(key, kind)
    if storage.exists(target):
        return target
    with _lock_for(target):
        if not storage.exists(target):
            storage.put_bytes(render_derivative(storage, key, kind), key=target)
    with _locks_guard:
        _locks.pop(target, None)
    return target
