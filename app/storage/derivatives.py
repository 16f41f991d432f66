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
from app.workpool import WorkPool
from ml.errors import ImageError
from ml.imageio import load_image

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


FileSource = str | bytes


def image_source(storage: Storage, key: str) -> FileSource:
    """What a work process can open for a stored image: its path where the store is a
    local folder, else its bytes (read here, since a Storage does not travel)."""
    path = storage.local_path(key)
    if path is not None:
        return str(path)
    with storage.open(key) as handle:
        return handle.read()


def _oriented_size(source: FileSource, name: str) -> tuple[int, int]:
    # Reads the header only, so the draft scale can be chosen before decoding.
    try:
        with Image.open(source if isinstance(source, str) else io.BytesIO(source)) as image:
            width, height = image.size
            orientation = image.getexif().get(0x0112, 1)
    except Exception as exc:  # Pillow raises many types for bad input
        raise ImageError(f"stored object {name}: not a decodable image ({exc})") from exc
    if orientation in (5, 6, 7, 8):
        width, height = height, width
    return width, height


def render_derivative(source: FileSource, kind: DerivativeKind, name: str = "image") -> bytes:
    """JPEG bytes of ``kind`` for an image file (EXIF orientation applied, no
    upscaling). Runs in a work process: ``source`` is a path or the file's bytes."""
    long_side = LONG_SIDE[kind]
    width, height = _oriented_size(source, name)
    scale = min(1.0, long_side / max(width, height))
    target = (max(1, round(width * scale)), max(1, round(height * scale)))
    image = load_image(source, reduce_to=target).image
    if image.size != target:
        image = image.resize(target, Image.Resampling.LANCZOS, reducing_gap=2.0)
    out = io.BytesIO()
    image.save(out, format="JPEG", quality=JPEG_QUALITY[kind], optimize=True)
    return out.getvalue()


def _lock_for(key: str) -> threading.Lock:
    with _locks_guard:
        return _locks.setdefault(key, threading.Lock())


def get_derivative(storage: Storage, key: str, kind: DerivativeKind, work: WorkPool) -> str:
    """The key of the cached ``kind`` derivative of ``key``, generating it the first time
    in one of ``work``'s processes.

    Raises ObjectNotFound when the source is missing and ml.errors.ImageError when it is
    not a decodable image.
    """
    target = derivative_key(key, kind)
    if storage.exists(target):
        return target
    with _lock_for(target):
        if not storage.exists(target):
            source = image_source(storage, key)
            storage.put_bytes(work.run(render_derivative, source, kind, key), key=target)
    with _locks_guard:
        _locks.pop(target, None)
    return target
