"""The Models screen's ONNX download, on both databases: the file onnxruntime runs gives
the version's predictions, it is built once, and every bad request gets a clear answer."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from app.images.models import Image
from app.modelversions import onnx as onnx_files
from app.modelversions.models import ModelVersion
from ml.bundle import load_bundle, new_bundle, save_bundle
from ml.ensemble import ensemble_logits
from ml.predictor import Predictor, whole_image_pixels
from tests.app.conftest import JobsEnv, assert_problem
from tests.support.factories import CLASSES, COLS, ROWS, add_model_version

pytestmark = pytest.mark.timeout(300)


def _session(data: bytes) -> ort.InferenceSession:
    return ort.InferenceSession(data, providers=["CPUExecutionProvider"])


def test_download_runs_in_onnxruntime_like_the_version(jobs_env: JobsEnv, tmp_path: Path) -> None:
    api, owner = jobs_env.api, jobs_env.owner
    pid = jobs_env.survey.project_id
    store = api.app.state.storage
    with api.app.state.sessionmaker() as session:
        version = add_model_version(session, store, tmp_path, pid, kind="seafeats", seed=3)
        version_id, bundle_key = version.id, version.file_key
    assert bundle_key is not None
    url = f"{jobs_env.base}/models/{version_id}/onnx"
    response = api.client.get(url, headers=owner)
    assert response.status_code == 200, response.text
    assert response.headers["content-disposition"] == (
        f'attachment; filename="project-{pid}-seafeats-{version_id}.onnx"'
    )
    model = _session(response.content)
    meta = {k: json.loads(v) for k, v in model.get_modelmeta().custom_metadata_map.items()}
    assert meta["classes"] == CLASSES and (meta["rows"], meta["cols"]) == (ROWS, COLS)
    assert meta["bundle_sha256"] == bundle_key

    with store.materialise(bundle_key) as path:
        bundle = load_bundle(path)
    image_id = jobs_env.survey.image_ids[0]
    with api.app.state.sessionmaker() as session:
        image = session.get(Image, image_id)
        assert image is not None
        photo = store.read_bytes(image.sha256)
    predictor = Predictor([bundle], precision="fp32", flips=False)  # one graph run
    loaded = predictor.load(photo)
    expected = ensemble_logits([predictor.model_logits(loaded)["seafeats"]]).numpy()
    pixels = whole_image_pixels(loaded.image, (COLS * 32, ROWS * 32))[None]
    probs = model.run(["probs"], {"pixels": np.ascontiguousarray(pixels)})[0]
    assert (probs.argmax(axis=1) == expected.argmax(axis=1)).all()
    assert np.abs(probs - expected).max() < 1e-3

    # Built once: the second download is the stored file, not a new export.
    assert store.exists(onnx_files.onnx_key(bundle_key))

    def no_export(*_args: object) -> None:
        raise AssertionError("exported twice")

    monkey = pytest.MonkeyPatch()
    monkey.setattr(onnx_files, "export_bundle_file", no_export)
    try:
        again = api.client.get(url, headers=owner)
    finally:
        monkey.undo()
    assert again.status_code == 200 and again.content == response.content

    # A viewer may download; a stranger sees no such version.
    api.user("viewer@example.org")
    api.add_member(owner, pid, "viewer@example.org", "viewer")
    viewer = api.user("viewer2@example.org")
    api.add_member(owner, pid, "viewer2@example.org", "viewer")
    assert api.client.get(url, headers=viewer).status_code == 200
    stranger = api.user("stranger@example.org")
    assert_problem(api.client.get(url, headers=stranger), 404)


def test_bad_downloads_say_why_and_store_nothing(jobs_env: JobsEnv, tmp_path: Path) -> None:
    api, owner = jobs_env.api, jobs_env.owner
    pid = jobs_env.survey.project_id
    store = api.app.state.storage
    base = f"{jobs_env.base}/models"
    with api.app.state.sessionmaker() as session:
        feats = add_model_version(session, store, tmp_path, pid, kind="seafeats", seed=1)
        clip = add_model_version(session, store, tmp_path, pid, kind="seaclip", seed=2)
        ids = [feats.id, clip.id]
        # A version whose stored file is not a bundle, and one at native resolution.
        garbage = store.put_bytes(b"not a model bundle")
        broken = ModelVersion(
            project_id=pid, kind="seafeats", file_key=garbage.key, classes=list(CLASSES)
        )
        torch.manual_seed(0)
        native_path = tmp_path / "native.pt"
        save_bundle(
            new_bundle("seafeats", CLASSES, rows=ROWS, cols=COLS, patch_size=None), native_path
        )
        native_file = store.put_bytes(native_path.read_bytes())
        native = ModelVersion(
            project_id=pid, kind="seafeats", file_key=native_file.key, classes=list(CLASSES)
        )
        missing = ModelVersion(
            project_id=pid, kind="seaclip", file_key="0" * 64, classes=list(CLASSES)
        )
        session.add_all([broken, native, missing])
        session.commit()
        broken_id, native_id, missing_id = broken.id, native.id, missing.id
    ensemble = api.client.post(f"{base}/ensemble", json={"component_ids": ids}, headers=owner)
    assert ensemble.status_code == 201, ensemble.text

    body = assert_problem(
        api.client.get(f"{base}/{ensemble.json()['id']}/onnx", headers=owner), 409
    )
    assert "ensemble" in body["detail"] and "members" in body["detail"]
    body = assert_problem(api.client.get(f"{base}/{broken_id}/onnx", headers=owner), 409)
    assert "not a readable model bundle" in body["detail"]
    assert str(tmp_path) not in body["detail"] and "/" not in body["detail"]
    body = assert_problem(api.client.get(f"{base}/{native_id}/onnx", headers=owner), 409)
    assert "native resolution" in body["detail"]
    body = assert_problem(api.client.get(f"{base}/{missing_id}/onnx", headers=owner), 404)
    assert "missing from storage" in body["detail"]
    for key in (garbage.key, native_file.key):
        assert not store.exists(onnx_files.onnx_key(key))
    assert_problem(api.client.get(f"{base}/999999/onnx", headers=owner), 404)
    assert_problem(api.client.get(f"{base}/{2**40}/onnx", headers=owner), 422)
    assert_problem(api.client.get(f"{base}/abc/onnx", headers=owner), 422)
    # Another project's version is not found through this project.
    other = api.project(owner, name="Other")
    assert_problem(
        api.client.get(f"/api/v1/projects/{other['id']}/models/{ids[0]}/onnx", headers=owner), 404
    )
