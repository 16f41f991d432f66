"""Inference API fixtures: the app (SQLite and PostgreSQL), an owner with a project and
untrained SeaFeats/SeaCLIP bundles (patch size 32) registered and active."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest

from app.db import utcnow
from app.inference.state import InferenceState, get_state
from app.modelversions.models import ModelVersion
from app.projects.models import DEFAULT_CLASSES
from ml.bundle import new_bundle, save_bundle
from tests.app.conftest import Api

CLASSES = [c["name"] for c in DEFAULT_CLASSES]


@pytest.fixture(scope="session")
def bundle_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bytes]:
    """Untrained bundles of both kinds (made once: saving a ResNet-18 is not free)."""
    import torch

    folder = tmp_path_factory.mktemp("bundles")
    files: dict[str, bytes] = {}
    for seed, kind in enumerate(("seafeats", "seaclip")):
        torch.manual_seed(seed)
        path = folder / f"{kind}.pt"
        save_bundle(new_bundle(kind, CLASSES, rows=5, cols=8, patch_size=32), path)
        files[kind] = path.read_bytes()
    return files


@dataclass
class InferEnv:
    api: Api
    owner: dict[str, str]
    project_id: int
    versions: dict[str, int] = field(default_factory=dict)

    def register(
        self, kind: str, data: bytes, *, status: str = "active", project_id: int | None = None
    ) -> int:
        app = self.api.app
        stored = app.state.storage.put_bytes(data)
        with app.state.sessionmaker() as session:
            version = ModelVersion(
                project_id=project_id or self.project_id,
                kind=kind,
                file_key=stored.key,
                file_sha256=stored.key,
                file_size=stored.size,
                classes=list(CLASSES),
                status=status,
                promoted_at=utcnow() if status == "active" else None,
            )
            session.add(version)
            session.commit()
            return version.id

    @property
    def state(self) -> InferenceState:
        return get_state(self.api.app)


# Predictors loaded by earlier tests, by cache key: building one costs seconds on these
# CPUs, and every test registers the same bundles (the key names their SHA-256 and the
# configuration). Only the tests about loading start from an empty cache.
_LOADED: dict[Any, Any] = {}


def make_env(
    api: Api, bundle_files: dict[str, bytes], *, warm: bool = True, **settings: object
) -> InferEnv:
    # Read by the inference state, which the first inference request builds.
    api.app.state.settings = api.app.state.settings.model_copy(update=settings)
    if warm:
        cache = get_state(api.app).cache
        cache._items.update(_LOADED)
        cache._items = _SharedItems(cache._items)
    owner = api.user("owner@example.org")
    project = api.project(owner)
    env = InferEnv(api=api, owner=owner, project_id=project["id"])
    for kind in ("seafeats", "seaclip"):
        env.versions[kind] = env.register(kind, bundle_files[kind])
    return env


class _SharedItems(OrderedDict[Any, Any]):
    """The cache's item dict, also remembering what it loads for later tests."""

    def __setitem__(self, key: Any, value: Any) -> None:
        super().__setitem__(key, value)
        _LOADED[key] = value


@pytest.fixture
def infer_env(api: Api, bundle_files: dict[str, bytes]) -> Iterator[InferEnv]:
    yield make_env(api, bundle_files, predict_rate_per_minute=0)


@pytest.fixture
def sample_bytes(sample_photo: Path) -> bytes:
    return sample_photo.read_bytes()
