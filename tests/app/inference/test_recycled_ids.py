"""A deleted model never answers again, on both databases: not under its own id, not
under an id that comes back, not from the API's loaded predictors."""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np
import pytest

from ml.bundle import new_bundle, save_bundle
from tests.app.conftest import Api
from tests.app.helpers import jpeg_bytes, multipart, multipart_headers
from tests.app.inference.conftest import CLASSES, InferEnv, make_env


@pytest.fixture(scope="session")
def other_bundle(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """A bundle no other test registers (its file must be deletable)."""
    import torch

    torch.manual_seed(11)
    path = tmp_path_factory.mktemp("other-bundle") / "seaclip.pt"
    save_bundle(new_bundle("seaclip", CLASSES, rows=5, cols=8, patch_size=32), path)
    return path.read_bytes()


def _probs(env: InferEnv, data: bytes, version_id: int) -> Any:
    response = env.api.client.post(
        "/api/v1/predict",
        params={"model_version_id": version_id},
        content=multipart([("file", "photo.jpg", data)]),
        headers=multipart_headers(env.owner),
    )
    assert response.status_code == 200, response.text
    return np.array([patch["probs"] for patch in response.json()["patches"]])


def _cached_contents(env: InferEnv) -> set[str]:
    return {content for key in env.state.cache._items for content in key[0]}


def test_a_deleted_models_id_never_answers_for_another_project(
    api: Api, bundle_files: dict[str, bytes], other_bundle: bytes
) -> None:
    """Predict with project B's newest model, delete it, register a model in project A:
    A's model gets a new id and answers with its own weights, and B's predictor has
    left the cache."""
    env = make_env(api, bundle_files, predict_rate_per_minute=0)
    photo = jpeg_bytes(96, 64, (30, 160, 60))
    other_project = api.project(env.owner, name="Project B")["id"]
    deleted_id = env.register("seaclip", other_bundle, status="candidate", project_id=other_project)
    deleted_probs = _probs(env, photo, deleted_id)
    response = api.client.delete(
        f"/api/v1/projects/{other_project}/models/{deleted_id}", headers=env.owner
    )
    assert response.status_code == 204, response.text
    cached_after_delete = _cached_contents(env)
    gone = api.client.post(
        "/api/v1/predict",
        params={"model_version_id": deleted_id},
        content=multipart([("file", "photo.jpg", photo)]),
        headers=multipart_headers(env.owner),
    )
    assert gone.status_code == 404, gone.text

    new_id = env.register("seafeats", bundle_files["seafeats"], status="candidate")
    new_probs = _probs(env, photo, new_id)
    np.testing.assert_array_equal(new_probs, _probs(env, photo, env.versions["seafeats"]))
    assert not np.allclose(new_probs, deleted_probs, atol=1e-3)
    assert new_id > deleted_id
    deleted_content = hashlib.sha256(other_bundle).hexdigest()
    assert deleted_content not in cached_after_delete
    assert hashlib.sha256(bundle_files["seafeats"]).hexdigest() in _cached_contents(env)
