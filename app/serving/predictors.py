"""The one predictor cache: loaded Predictors kept across requests and jobs, an LRU
keyed by what the models are (their bundles' SHA-256), the grid and the configuration.

Keys name a bundle's content, never a version id: an id that a deleted version held
can come back as another version, and must not find the old model. Bundles are read
from storage by file key and their SHA-256 checked against the registry before use, so
a damaged or swapped file is never served, by the API or by a worker. Concurrent
requests for the same key wait for one load. The API keeps one cache on its app state;
a worker process keeps one from ``process_cache``; both are configured by
``PredictorConfig.of`` from the same settings, so ``/predict`` and the stored maps
agree. ``evict`` drops a deleted bundle from every cache of this process.
"""

from __future__ import annotations

import threading
import weakref
from collections import OrderedDict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from types import EllipsisType

from app.config import Settings
from app.modelversions.models import ModelVersion
from app.storage import Storage, get_storage
from ml.bundle import file_sha256, load_bundle
from ml.errors import BundleError
from ml.predictor import Precision, Predictor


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

    @property
    def content(self) -> str:
        """The bundle's identity: its SHA-256 (the file key is one too: files are
        stored under the SHA-256 of their bytes)."""
        return self.sha256 or self.file_key


@dataclass(frozen=True)
class PredictorConfig:
    """How Predictors are built, the same for the API and the workers."""

    device: str | None
    precision: Precision
    compile: bool
    # 0: each bundle's own input size; -1: native resolution; else that size.
    patch_size: int
    max_pixels: int

    @classmethod
    def of(cls, settings: Settings) -> PredictorConfig:
        return cls(
            device=settings.predict_device or None,
            precision=settings.predict_precision,
            compile=settings.predict_compile,
            patch_size=settings.predict_patch_size,
            max_pixels=settings.max_image_pixels,
        )


CacheKey = tuple[tuple[str, ...], int, int, PredictorConfig]

# Every cache of this process, so a deleted bundle leaves all of them.
_ALL_CACHES: weakref.WeakSet[PredictorCache] = weakref.WeakSet()
_ALL_LOCK = threading.Lock()


def evict(contents: Iterable[str]) -> int:
    """Drop the Predictors that run any of these bundles (by SHA-256) from every cache
    of this process; returns how many went."""
    gone = set(contents)
    with _ALL_LOCK:
        caches = list(_ALL_CACHES)
    return sum(cache.evict(gone) for cache in caches)


class PredictorCache:
    def __init__(self, storage: Storage, config: PredictorConfig, *, size: int) -> None:
        self.storage = storage
        self.config = config
        self.size = size
        self.loads = 0
        self._items: OrderedDict[CacheKey, Predictor] = OrderedDict()
        self._lock = threading.Lock()
        self._loading: dict[CacheKey, threading.Lock] = {}
        with _ALL_LOCK:
            _ALL_CACHES.add(self)

    def key(self, refs: tuple[BundleRef, ...], rows: int, cols: int) -> CacheKey:
        # The configuration too: tests share loaded Predictors between caches.
        return (tuple(ref.content for ref in refs), rows, cols, self.config)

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

    def evict(self, contents: set[str]) -> int:
        """Drop the Predictors that run any of these bundles; returns how many."""
        with self._lock:
            keys = [key for key in self._items if contents.intersection(key[0])]
            for key in keys:
                del self._items[key]
        return len(keys)

    def _load(self, refs: tuple[BundleRef, ...], rows: int, cols: int) -> Predictor:
        bundles = []
        for ref in refs:
            with self.storage.materialise(ref.file_key) as path:
                if ref.sha256 and file_sha256(path) != ref.sha256:
                    raise BundleError(
                        f"the stored file of model version {ref.version_id} fails its SHA-256 check"
                    )
                bundles.append(load_bundle(path))
        config = self.config
        patch_size: int | EllipsisType | None = (
            ... if config.patch_size == 0 else None if config.patch_size < 0 else config.patch_size
        )
        return Predictor(
            bundles,
            device=config.device,
            rows=rows,
            cols=cols,
            patch_size=patch_size,
            precision=config.precision,
            compile=config.compile,
            max_pixels=config.max_pixels,
        )


_PROCESS_CACHES: dict[str, PredictorCache] = {}
_PROCESS_LOCK = threading.Lock()
# Workers keep few models loaded: each predict or scoring job uses one or two.
PROCESS_CACHE_SIZE = 2


def process_cache(settings: Settings) -> PredictorCache:
    """This process's cache for jobs (workers), one per store, made on first use."""
    where = settings.storage_url or str(settings.storage_dir.resolve())
    with _PROCESS_LOCK:
        cache = _PROCESS_CACHES.get(where)
        if cache is None:
            cache = PredictorCache(
                get_storage(settings),
                PredictorConfig.of(settings),
                size=min(PROCESS_CACHE_SIZE, settings.predict_cache_size),
            )
            _PROCESS_CACHES[where] = cache
        return cache


def predictor_for(
    members: Sequence[ModelVersion], rows: int, cols: int, settings: Settings
) -> Predictor:
    """A loaded Predictor for ``members`` (see ``app.serving.service.members_of``)."""
    return process_cache(settings).get(tuple(BundleRef.of(m) for m in members), rows, cols)
