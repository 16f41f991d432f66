"""POST /api/v1/predict on both databases: the prediction JSON on the real sample photo,
overlays, model reuse, rate and concurrency limits, and hostile input."""

from __future__ import annotations

import base64
import io
import logging
from typing import Any

import numpy as np
import pytest
from PIL import Image

from app.auth import service as auth_service
from app.auth.models import User
from app.inference import running
from app.inference.state import caller_key
from app.modelversions.models import ModelVersion
from ml.image_prediction import ImagePrediction
from tests.app.conftest import Api, assert_problem
from tests.app.helpers import jpeg_bytes, multipart, multipart_headers, png_header_claiming
from tests.app.inference.conftest import CLASSES, InferEnv, make_env


def post(
    env: InferEnv, data: bytes | None, *, headers: dict[str, str] | None = None, **params: Any
) -> Any:
    parts = [] if data is None else [("file", "photo.jpg", data)]
    return env.api.client.post(
        "/api/v1/predict",
        params=params,
        content=multipart(parts),
        headers=multipart_headers(env.owner if headers is None else headers),
    )


def test_predicts_sample_photo_with_both_active_models(
    infer_env: InferEnv, sample_bytes: bytes
) -> None:
    response = post(infer_env, sample_bytes, project_id=infer_env.project_id)
    assert response.status_code == 200, response.text
    body = response.json()
    assert (body["width"], body["height"], body["rows"], body["cols"]) == (904, 470, 5, 8)
    assert body["classes"] == CLASSES
    assert body["image"] == "photo.jpg"
    assert len(body["patches"]) == 40
    # Row-major, boxes tile the photo exactly.
    assert [(p["row"], p["col"]) for p in body["patches"]] == [
        (r, c) for r in range(5) for c in range(8)
    ]
    assert sum(p["w"] * p["h"] for p in body["patches"]) == 904 * 470
    assert max(p["x"] + p["w"] for p in body["patches"]) == 904
    assert max(p["y"] + p["h"] for p in body["patches"]) == 470
    for patch in body["patches"]:
        assert abs(sum(patch["probs"]) - 1) < 1e-4
        assert patch["label"] == CLASSES[int(np.argmax(patch["probs"]))]
    used = {v["kind"]: v["id"] for v in body["model_versions"]}
    assert used == infer_env.versions
    assert "overlay_png" not in body
    ImagePrediction.from_json(body)  # the prediction JSON record round-trips


def test_model_version_and_grid_override(infer_env: InferEnv) -> None:
    sample_bytes = jpeg_bytes(120, 90)
    version = infer_env.versions["seaclip"]
    response = post(infer_env, sample_bytes, model_version_id=version, rows=2, cols=3)
    assert response.status_code == 200, response.text
    body = response.json()
    assert [v["id"] for v in body["model_versions"]] == [version]
    assert (body["rows"], body["cols"], len(body["patches"])) == (2, 3, 6)
    # Form fields work as well as query parameters.
    content = multipart([("file", "a.jpg", sample_bytes)])
    content = content.replace(
        b"--seagrass-test-boundary-7d1f--",
        b'--seagrass-test-boundary-7d1f\r\nContent-Disposition: form-data; name="rows"\r\n\r\n1\r\n'
        b"--seagrass-test-boundary-7d1f--",
    )
    response = infer_env.api.client.post(
        "/api/v1/predict",
        params={"model_version_id": version, "cols": 4},
        content=content,
        headers=multipart_headers(infer_env.owner),
    )
    assert response.status_code == 200, response.text
    assert (response.json()["rows"], response.json()["cols"]) == (1, 4)


def test_raw_image_body(infer_env: InferEnv) -> None:
    response = infer_env.api.client.post(
        "/api/v1/predict",
        params={"project_id": infer_env.project_id},
        content=jpeg_bytes(120, 90),
        headers={**infer_env.owner, "Content-Type": "image/jpeg"},
    )
    assert response.status_code == 200, response.text
    assert len(response.json()["patches"]) == 40


def test_overlay_json_and_png(infer_env: InferEnv, sample_bytes: bytes) -> None:
    response = post(
        infer_env, jpeg_bytes(300, 200), project_id=infer_env.project_id, overlay="true"
    )
    assert response.status_code == 200, response.text
    png = base64.b64decode(response.json()["overlay_png"])
    with Image.open(io.BytesIO(png)) as image:
        assert image.format == "PNG" and image.width >= 640  # small photos are enlarged
    response = post(
        infer_env,
        sample_bytes,
        headers={**infer_env.owner, "Accept": "image/png"},
        project_id=infer_env.project_id,
    )
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "image/png"
    assert response.headers["x-model-versions"] == ",".join(
        str(infer_env.versions[k]) for k in ("seafeats", "seaclip")
    )
    with Image.open(io.BytesIO(response.content)) as image:
        assert image.format == "PNG"


def test_models_stay_loaded_across_requests(
    api: Api, bundle_files: dict[str, bytes], sample_bytes: bytes
) -> None:
    infer_env = make_env(api, bundle_files, warm=False, predict_rate_per_minute=0)
    small = jpeg_bytes(80, 60)
    assert post(infer_env, small, project_id=infer_env.project_id).status_code == 200
    cache = infer_env.state.cache
    assert cache.loads == 1
    first = next(iter(cache._items.values()))
    for _ in range(2):
        assert post(infer_env, small, project_id=infer_env.project_id).status_code == 200
    assert cache.loads == 1
    assert next(iter(cache._items.values())) is first
    # Another grid is another Predictor; the first stays cached.
    assert (
        post(infer_env, small, project_id=infer_env.project_id, rows=2, cols=2).status_code == 200
    )
    assert cache.loads == 2 and len(cache) == 2
    assert post(infer_env, small, project_id=infer_env.project_id).status_code == 200
    assert cache.loads == 2


def test_tampered_bundle_is_refused(
    infer_env: InferEnv, bundle_files: dict[str, bytes], caplog: pytest.LogCaptureFixture
) -> None:
    version = infer_env.register("seafeats", bundle_files["seafeats"], status="candidate")
    with infer_env.api.app.state.sessionmaker() as session:
        row = session.get(ModelVersion, version)
        assert row is not None
        row.file_sha256 = "0" * 64
        session.commit()
    with caplog.at_level(logging.ERROR, logger="app.inference.running"):
        response = post(infer_env, jpeg_bytes(80, 60), model_version_id=version)
    detail = assert_problem(response, 500)["detail"]
    assert f"model version(s) {version} could not be loaded or run" in detail
    assert "SHA-256" in caplog.text  # the reason is in the server log


def test_unreadable_bundle_answers_without_server_paths(
    infer_env: InferEnv, caplog: pytest.LogCaptureFixture
) -> None:
    """A stored model file that is not a bundle: the reason (which names the file on the
    server) is logged, and the client is told which version failed and what to do."""
    garbage = b"not a model bundle" * 64
    version = infer_env.register("seafeats", garbage, status="candidate")
    storage_root = str(infer_env.api.app.state.storage.root)
    with caplog.at_level(logging.ERROR, logger="app.inference.running"):
        response = post(infer_env, jpeg_bytes(80, 60), model_version_id=version)
    body = assert_problem(response, 500)
    assert body["detail"] == (
        f"model version(s) {version} could not be loaded or run; retry with another "
        "model_version_id, or ask the administrator to check the server log"
    )
    assert storage_root not in response.text and "/" not in body["detail"]
    assert "not a readable model bundle" in caplog.text
    # Other versions still answer: the failure stored nothing in the cache.
    ok = post(infer_env, jpeg_bytes(80, 60), model_version_id=infer_env.versions["seafeats"])
    assert ok.status_code == 200, ok.text


def test_rate_limit_answers_429_with_retry_after(api: Api, bundle_files: dict[str, bytes]) -> None:
    env = make_env(api, bundle_files, predict_rate_per_minute=6, predict_rate_burst=2)
    env.state.rate.clock = lambda: 1000.0  # no refill while the requests run
    image = jpeg_bytes(80, 60)
    for _ in range(2):
        assert post(env, image, project_id=env.project_id).status_code == 200
    response = post(env, image, project_id=env.project_id)
    body = assert_problem(response, 429)
    assert int(response.headers["retry-after"]) == 10  # one token per 10 s
    assert "predictions per user per minute" in body["detail"]
    # The limit is per user: another token of the same user is limited too (more tokens
    # buy no more predictions); another user is not.
    second = second_token(api, "owner@example.org")
    response = post(env, image, headers=second, project_id=env.project_id)
    assert "rate limit" in assert_problem(response, 429)["detail"]
    other = api.user("other@example.org")
    api.add_member(env.owner, env.project_id, "other@example.org", "viewer")
    assert post(env, image, headers=other, project_id=env.project_id).status_code == 200


def second_token(api: Api, email: str) -> dict[str, str]:
    """Bearer headers for another API token of an existing user."""
    with api.app.state.sessionmaker() as session:
        user = session.get(User, api.users[email])
        assert user is not None
        _, plain = auth_service.create_api_token(session, user, "second")
        session.commit()
    return {"Authorization": f"Bearer {plain}"}


def test_concurrency_caps_answer_429(api: Api, bundle_files: dict[str, bytes]) -> None:
    env = make_env(
        api,
        bundle_files,
        predict_rate_per_minute=0,
        predict_max_concurrent_per_token=1,
        predict_max_concurrent=2,
    )
    image = jpeg_bytes(80, 60)
    with api.app.state.sessionmaker() as session:
        user = session.get(User, api.users["owner@example.org"])
        assert user is not None
        key = caller_key(user)
    limiter = env.state.concurrency
    release = limiter.acquire(key)  # one request of this user in flight
    response = post(env, image, project_id=env.project_id)
    assert "per user" in assert_problem(response, 429)["detail"]
    assert response.headers["retry-after"] == "1"
    # Another token of the same user shares the cap.
    second = second_token(api, "owner@example.org")
    response = post(env, image, headers=second, project_id=env.project_id)
    assert "per user" in assert_problem(response, 429)["detail"]
    release()
    release_other = limiter.acquire("user:other-1")
    limiter.acquire("user:other-2")  # the server-wide cap is reached
    response = post(env, image, project_id=env.project_id)
    assert "maximum" in assert_problem(response, 429)["detail"]
    release_other()
    assert post(env, image, project_id=env.project_id).status_code == 200
    assert limiter.in_flight == 1  # the finished request gave its slot back


def test_concurrent_requests_share_the_cap(api: Api, bundle_files: dict[str, bytes]) -> None:
    """Real parallel requests from one token: those over its cap get 429, none fail."""
    sample_bytes = jpeg_bytes(80, 60)
    import threading
    import time

    env = make_env(api, bundle_files, predict_rate_per_minute=0, predict_max_concurrent_per_token=1)
    assert post(env, sample_bytes, project_id=env.project_id).status_code == 200  # warm
    original = running.infer
    gate = threading.Event()

    def slow_infer(*args: Any) -> Any:
        gate.wait(5)
        return original(*args)

    statuses: list[int] = []
    running.infer = slow_infer  # type: ignore[assignment]
    try:
        threads = [
            threading.Thread(
                target=lambda: statuses.append(
                    post(env, sample_bytes, project_id=env.project_id).status_code
                )
            )
            for _ in range(3)
        ]
        for thread in threads:
            thread.start()
        deadline = time.monotonic() + 5
        while statuses.count(429) < 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        gate.set()
        for thread in threads:
            thread.join(10)
    finally:
        running.infer = original  # type: ignore[assignment]
    assert sorted(statuses) == [200, 429, 429]


# ------------------------------------------------------------------ hostile input


def test_hostile_inputs(
    infer_env: InferEnv, sample_bytes: bytes, bundle_files: dict[str, bytes]
) -> None:
    env = infer_env
    pid = env.project_id
    client = env.api.client
    cases: list[tuple[Any, int, str]] = [
        (post(env, None, project_id=pid), 400, "no image"),
        (post(env, b"", project_id=pid), 400, "empty"),
        (post(env, b"%PDF-1.4 not an image at all", project_id=pid), 415, "not an image"),
        (post(env, sample_bytes[: len(sample_bytes) // 3], project_id=pid), 422, "truncated"),
        (post(env, png_header_claiming(60_000, 60_000), project_id=pid), 413, "pixels"),
        (post(env, sample_bytes, model_version_id=999_999), 404, "not found"),
        (post(env, sample_bytes, project_id=999_999), 404, "not found"),
        (post(env, sample_bytes), 422, "project_id"),
        (post(env, sample_bytes, project_id=pid, rows=0), 422, "rows"),
        (post(env, sample_bytes, project_id=pid, rows=5000, cols=8), 422, "maximum"),
        (post(env, sample_bytes, project_id=pid, cols="x"), 422, "cols"),
        (post(env, jpeg_bytes(6, 4), project_id=pid), 422, "smaller than"),
        (
            client.post(
                "/api/v1/predict",
                params={"project_id": pid},
                json={"file": "x"},
                headers=env.owner,
            ),
            415,
            "multipart",
        ),
        (
            client.post(
                "/api/v1/predict",
                params={"project_id": pid},
                content=multipart(
                    [("file", "a.jpg", sample_bytes), ("file", "b.jpg", sample_bytes)]
                ),
                headers=multipart_headers(env.owner),
            ),
            400,
            "one image",
        ),
        (
            client.post(
                "/api/v1/predict",
                params={"project_id": pid},
                content=b'--x\r\nContent-Disposition: form-data; name="file"\r\n\r\nabc',
                headers={**env.owner, "Content-Type": "multipart/form-data; boundary=x"},
            ),
            400,
            "closing boundary",
        ),
        (
            client.post(
                "/api/v1/predict",
                params={"project_id": pid},
                content=sample_bytes,
                headers={**env.owner, "Content-Type": "multipart/form-data"},
            ),
            400,
            "boundary",
        ),
    ]
    for response, status, words in cases:
        body = assert_problem(response, status)
        assert words in body["detail"], (status, body["detail"])
    assert_problem(post(env, sample_bytes, headers={}, project_id=pid), 401)
    assert_problem(
        post(env, sample_bytes, headers={"Authorization": "Bearer nope"}, project_id=pid), 401
    )


def test_other_users_projects_and_models_are_404(infer_env: InferEnv) -> None:
    env = infer_env
    sample_bytes = jpeg_bytes(80, 60)
    stranger = env.api.user("stranger@example.org")
    own = env.api.project(stranger, name="Stranger's")
    assert_problem(post(env, sample_bytes, headers=stranger, project_id=env.project_id), 404)
    assert_problem(
        post(env, sample_bytes, headers=stranger, model_version_id=env.versions["seafeats"]), 404
    )
    # A version of another project does not answer for this one either.
    assert_problem(
        post(
            env,
            sample_bytes,
            headers=stranger,
            project_id=own["id"],
            model_version_id=env.versions["seafeats"],
        ),
        404,
    )
    # The stranger's own project has no active model.
    body = assert_problem(post(env, sample_bytes, headers=stranger, project_id=own["id"]), 422)
    assert "no active model" in body["detail"]
    # A viewer of the project may predict.
    env.api.add_member(env.owner, env.project_id, "stranger@example.org", "viewer")
    assert post(env, sample_bytes, headers=stranger, project_id=env.project_id).status_code == 200


def test_body_over_the_limit_is_413(
    api: Api, bundle_files: dict[str, bytes], sample_bytes: bytes
) -> None:
    env = make_env(api, bundle_files, predict_rate_per_minute=0, predict_max_bytes=50_000)
    assert len(sample_bytes) > 50_000
    body = assert_problem(post(env, sample_bytes, project_id=env.project_id), 413)
    assert "50,000" in body["detail"]
    # Streamed without a Content-Length, the limit still holds.
    response = env.api.client.post(
        "/api/v1/predict",
        params={"project_id": env.project_id},
        content=iter([sample_bytes[i : i + 8192] for i in range(0, len(sample_bytes), 8192)]),
        headers={**env.owner, "Content-Type": "image/jpeg"},
    )
    assert_problem(response, 413)
    assert env.state.concurrency.in_flight == 0


@pytest.mark.parametrize("only", ["seafeats", "seaclip"])
def test_single_active_model_answers_alone(
    api: Api, bundle_files: dict[str, bytes], only: str
) -> None:
    env = make_env(api, bundle_files, predict_rate_per_minute=0)
    other = "seaclip" if only == "seafeats" else "seafeats"
    with api.app.state.sessionmaker() as session:
        from app.modelversions.models import ModelVersion

        row = session.get(ModelVersion, env.versions[other])
        assert row is not None
        row.status = "retired"
        session.commit()
    response = post(env, jpeg_bytes(80, 60), project_id=env.project_id)
    assert response.status_code == 200, response.text
    assert [v["kind"] for v in response.json()["model_versions"]] == [only]


def test_inference_runs_without_holding_a_database_connection(
    infer_env: InferEnv, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The request reads what it needs (caller, project, models, grid), gives its
    connection back to the pool, and only then waits for image memory and runs the
    models, so slow predictions cannot starve other requests of connections."""

    pool = infer_env.api.app.state.sessionmaker.kw["bind"].pool
    checked_out: list[int] = []
    real = running.infer

    def watched(*args: Any) -> Any:
        checked_out.append(pool.checkedout())
        return real(*args)

    monkeypatch.setattr(running, "infer", watched)
    response = post(infer_env, jpeg_bytes(64, 48, (30, 120, 60)), project_id=infer_env.project_id)
    assert response.status_code == 200, response.text
    assert response.json()["model_versions"]  # the answer still names the models
    assert checked_out == [0]
