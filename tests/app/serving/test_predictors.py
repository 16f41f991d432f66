"""The predictor cache: keyed by bundle content and configuration (never by version id),
one configuration from the settings for the API and the workers, eviction."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from app.config import Settings, get_settings
from app.serving import predictors
from app.serving.predictors import BundleRef, PredictorCache, PredictorConfig
from app.storage import get_storage

# Each predict setting changed from its default.
CHANGED_SETTINGS: list[dict[str, Any]] = [
    {"predict_patch_size": 48},
    {"predict_patch_size": -1},
    {"predict_precision": "fp32"},
    {"predict_precision": "bf16"},
    {"predict_device": "cpu"},
    {"predict_device": "cuda:1"},
    {"predict_compile": True},
    {"max_image_pixels": 1_000_000},
]


def _cache(tmp_path: Path, **settings: Any) -> PredictorCache:
    config = Settings(storage_dir=tmp_path / "files", **settings)
    return PredictorCache(get_storage(config), PredictorConfig.of(config), size=2)


@pytest.fixture
def worker_settings(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Iterator[None]:
    """A process whose settings come from the environment, as a worker's do."""
    monkeypatch.setenv("SEAGRASS_STORAGE_DIR", str(tmp_path / "files"))
    monkeypatch.setattr(predictors, "_PROCESS_CACHES", {})
    get_settings.cache_clear()
    yield
    get_settings.cache_clear()


def test_keys_name_bundle_content_not_version_ids(tmp_path: Path) -> None:
    """A version id that comes back for another bundle is another key; another version
    over the same bundle is the same one."""
    cache = _cache(tmp_path)
    deleted = BundleRef(3, "a" * 64, "a" * 64)
    recycled = BundleRef(3, "b" * 64, "b" * 64)
    same_file = BundleRef(9, "a" * 64, "a" * 64)
    assert cache.key((deleted,), 5, 8) != cache.key((recycled,), 5, 8)
    assert cache.key((deleted,), 5, 8) == cache.key((same_file,), 5, 8)
    # A version registered without its SHA-256 is named by its file key (the same hash).
    assert BundleRef(4, "c" * 64, None).content == "c" * 64


@pytest.mark.parametrize("changed", CHANGED_SETTINGS, ids=lambda c: "-".join(map(str, c.items())))
def test_workers_build_predictors_from_the_predict_settings(
    worker_settings: None, monkeypatch: pytest.MonkeyPatch, tmp_path: Path, changed: dict[str, Any]
) -> None:
    """The workers' cache is configured by the same settings as the API's."""
    default = PredictorConfig.of(Settings())
    for name, value in changed.items():
        monkeypatch.setenv(f"SEAGRASS_{name.upper()}", str(value).lower())
    get_settings.cache_clear()
    api_cache = _cache(tmp_path, **changed)
    assert predictors.process_cache(get_settings()).config == api_cache.config
    assert api_cache.config != default


def test_evict_drops_every_predictor_of_a_bundle_from_every_cache(tmp_path: Path) -> None:
    first, second = _cache(tmp_path), _cache(tmp_path, predict_patch_size=48)
    gone, kept = BundleRef(1, "a" * 64, "a" * 64), BundleRef(2, "b" * 64, "b" * 64)
    marker: Any = object()  # evict reads keys only; no model is loaded here
    for cache in (first, second):
        cache._items[cache.key((gone,), 5, 8)] = marker
        cache._items[cache.key((gone, kept), 5, 8)] = marker  # an ensemble over it
        cache._items[cache.key((kept,), 5, 8)] = marker
    assert predictors.evict(["a" * 64]) == 4
    assert list(first._items) == [first.key((kept,), 5, 8)]
    assert list(second._items) == [second.key((kept,), 5, 8)]
