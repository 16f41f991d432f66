"""The one predictor cache: loaded Predictors kept across requests and jobs, an LRU
keyed by (model versions, grid, device).

Bundles are read from storage by file key and their SHA-256 checked against the
registry before use, so a damaged or swapped file is never served, by the API or by a
worker. Concurrent requests for the same key wait for one load. The API keeps one cache
on its app state; a worker process keeps one from ``process_cache``.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from types import EllipsisType

from app.config import get_settings
from app.modelversions.models import ModelVersion
from app.storage import Storage, get_storage
from ml.bundle import file_sha256, load_bundle
from ml.errors import BundleError
from ml.predict import Precision, Predictor


@dataclass(frozen=True)
class BundleRef:
    """What the cache needs of one model version."""

    version_id: int
    file_key: str
    sha256: str | None

    @classmethod
    def of(cls, version: ModelVersion) -> BundleRef:
        assert version.file_key is not None  # members_of refuses versions without a file
        return cls(version.id, version.file_key, version.file_sha256)


CacheKey = tuple[tuple[int, ...], int, int, str, int]


class PredictorCache:
    def __init__(
        self,
        storage: Storage,
        *,
        size: int,
        device: str | None,
        precision: Precision,
        compile: bool,
        patch_size: int,
        max_pixels: int,
    ) -> None:
        self.storage = storage
        self.size = size
        self.device = device
        self.precision: Precision = precision
        self.compile = compile
        # 0: each bundle's own input size; -1: native resolution; else that size.
        self.patch_size = patch_size
        self.max_pixels = max_pixels
        self.loads = 0
        self._items: OrderedDict[CacheKey, Predictor] = OrderedDict()
        self._lock = threading.Lock()
        self._loading: dict[CacheKey, threading.Lock] = {}

    def key(self, refs: tuple[BundleRef, ...], rows: int, cols: int) -> CacheKey:
        return (
            tuple(ref.version_id for ref in refs),
            rows,
            cols,
            self.device or "auto",
            self.patch_size,
        )

    def get(self, refs: tuple[BundleRef, ...], rows: int, cols: int) -> Predictor:
        key = self.key(refs, rows, cols)
        with self._lock:
            found = self._items.get(key)
            if found is not None:
                self._items.move_to_end(key)
                return found
            load_lock = self._loading.setdefault(key, threading.Lock())
        with load_lock:
            with self._lock:
                found = self._items.get(key)
                if found is not None:
                    return found
            predictor = self._load(refs, rows, cols)
            with self._lock:
                self._items[key] = predictor
                self.loads += 1
                self._loading.pop(key, None)
                while len(self._items) > self.size:
                    self._items.popitem(last=False)
            return predictor

    def __len__(self) -> int:
        return len(self._items)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()

    def _load(self, refs: tuple[BundleRef, ...], rows: int, cols: int) -> Predictor:
        bundles = []
        for ref in refs:
            with self.storage.materialise(ref.file_key) as path:
                if ref.sha256 and file_sha256(path) != ref.sha256:
                    raise BundleError(
                        f"the stored file of model version {ref.version_id} fails its SHA-256 check"
                    )
                bundles.append(load_bundle(path))
        patch_size: int | EllipsisType | None = (
            ... if self.patch_size == 0 else None if self.patch_size < 0 else self.patch_size
        )
        return Predictor(
            bundles,
            device=self.device or None,
            rows=rows,
            cols=cols,
            patch_size=patch_size,
            precision=self.precision,
            compile=self.compile,
            max_pixels=self.max_pixels,
        )


_PROCESS_CACHES: dict[str, PredictorCache] = {}
_PROCESS_LOCK = threading.Lock()
# Workers keep few models loaded: each predict or scoring job uses one or two.
PROCESS_CACHE_SIZE = 2


def process_cache() -> PredictorCache:
    """This process's cache for jobs (workers), one per store, made on first use."""
    settings = get_settings()
    where = settings.storage_url or str(settings.storage_dir.resolve())
    with _PROCESS_LOCK:
        cache = _PROCESS_CACHES.get(where)
        if cache is None:
            cache = PredictorCache(
                get_storage(settings),
                size=PROCESS_CACHE_SIZE,
                device=None,
                precision="auto",
                compile=False,
                patch_size=0,
                max_pixels=settings.max_image_pixels,
            )
            _PROCESS_CACHES[where] = cache
        return cache


def predictor_for(members: Sequence[ModelVersion], rows: int, cols: int) -> Predictor:
    """A loaded Predictor for ``members`` (see ``app.serving.service.members_of``)."""
    return process_cache().get(tuple(BundleRef.of(m) for m in members), rows, cols)
