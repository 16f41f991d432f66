"""The serving rule, and every consumer of it answering the same versions: the upload
hook, the predict job's default, batch and synchronous prediction, the review queue,
exports and the project's ``serving`` block; a manual promote moves all of them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import select

from app.auth.models import User
from app.exports import service as exports
from app.flows.predicting import on_images_uploaded, predict_version
from app.inference.batch import batch_version
from app.jobs.models import Job
from app.modelversions import service as registry
from app.modelversions.models import ModelVersion
from app.predictions.service import upsert_prediction
from app.projects.models import Project
from app.serving.service import serving
from tests.app.conftest import JobsEnv
from tests.app.helpers import jpeg_bytes, multipart, multipart_headers
from tests.support.factories import COLS, ROWS, add_model_version


def _versions(env: JobsEnv, tmp_path: Path, *specs: tuple[str, str]) -> list[ModelVersion]:
    api = env.api
    out = []
    with api.app.state.sessionmaker() as session:
        for seed, (kind, status) in enumerate(specs):
            version = add_model_version(
                session,
                api.app.state.storage,
                tmp_path,
                env.survey.project_id,
                kind=kind,
                seed=seed,
            )
            if status == "active":
                registry.promote(session, version, None)
            out.append(version)
        session.expunge_all()
    return out


def _predict_jobs(env: JobsEnv) -> list[Job]:
    with env.api.app.state.sessionmaker() as session:
        jobs = session.scalars(
            select(Job).where(Job.project_id == env.survey.project_id, Job.kind == "predict")
        )
        return list(jobs)


def _what_every_consumer_answers(env: JobsEnv) -> dict[str, Any]:
    """The versions each consumer uses now, by consumer."""
    api, pid = env.api, env.survey.project_id
    image = env.survey.image_ids[0]
    answers: dict[str, Any] = {}
    with api.app.state.sessionmaker() as session:
        # An identical job still queued from before counts: it is what the hook answers.
        queued = [
            session.get(Job, i)
            for i in on_images_uploaded(session, pid, [image], None, api.app.state.settings)
        ]
        answers["upload hook"] = sorted(j.inputs["model_version_id"] for j in queued if j)
        answers["predict job"] = predict_version(session, pid, None).id
        user = session.scalars(select(User)).first()
        assert user is not None
        answers["batch"] = batch_version(session, pid, None, user).id
        shown = serving(session, pid)
        # Predictions of every stored version, so the review queue and exports can choose.
        for version_id in shown.stored_version_ids:
            probs = np.full((ROWS * COLS, 4), 0.1)
            probs[:, version_id % 4] = 0.7
            upsert_prediction(session, image, version_id, ROWS, COLS, probs)
        session.commit()
        project = session.get(Project, pid)
        assert project is not None
        records = exports.iter_records(session, exports.export_project(project), shown.version)
        chosen = next(r for r in records if r.image.id == image)
        assert chosen.prediction is not None
        answers["exports"] = int(chosen.prediction.model_version.rsplit("-", 1)[1])
    read = api.client.get(f"{env.base}", headers=env.owner).json()["serving"]
    answers["project read"] = (read["version_id"], read["member_ids"])
    response = api.client.post(
        "/api/v1/predict",
        params={"project_id": pid},
        content=multipart([("file", "photo.jpg", jpeg_bytes(COLS * 32, ROWS * 32))]),
        headers=multipart_headers(env.owner),
    )
    assert response.status_code == 200, response.text
    answers["/predict"] = [m["id"] for m in response.json()["model_versions"]]
    queue = api.client.get(f"{env.base}/review-queue", headers=env.owner).json()
    answers["review queue"] = queue["models"]
    return answers


def _expect_all_agree(answers: dict[str, Any], version_id: int, member_ids: list[int]) -> None:
    stored = sorted({version_id, *member_ids})
    assert answers["upload hook"] == stored
    assert answers["predict job"] == version_id
    assert answers["batch"] == version_id
    assert answers["exports"] == version_id
    assert answers["project read"] == (version_id, member_ids)
    assert answers["/predict"] == member_ids
    assert sorted(answers["review queue"].values()) == stored


def test_every_consumer_answers_the_active_pair_and_follows_a_manual_promote(
    jobs_env: JobsEnv, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import app.queue as queue_module

    api = jobs_env.api
    monkeypatch.setattr(queue_module, "get_queue_client", lambda settings=None: api.app.state.queue)
    seafeats, seaclip, newer = _versions(
        jobs_env, tmp_path, ("seafeats", "active"), ("seaclip", "active"), ("seafeats", "candidate")
    )
    answers = _what_every_consumer_answers(jobs_env)
    with api.app.state.sessionmaker() as session:
        pair = serving(session, jobs_env.survey.project_id)
        assert pair.rule == "the active SeaFeats and SeaCLIP together"
        assert pair.version is not None and pair.version.kind == "ensemble"
        assert pair.version.components == [seafeats.id, seaclip.id]
        ensemble_id = pair.version.id
    _expect_all_agree(answers, ensemble_id, [seafeats.id, seaclip.id])

    # Promoting by hand changes what answers everywhere, and queues the refresh at once.
    before = {j.id for j in _predict_jobs(jobs_env)}
    response = api.client.post(f"{jobs_env.base}/models/{newer.id}/promote", headers=jobs_env.owner)
    assert response.status_code == 200, response.text
    refresh = [j for j in _predict_jobs(jobs_env) if j.id not in before]
    with api.app.state.sessionmaker() as session:
        after = serving(session, jobs_env.survey.project_id)
        assert after.member_ids == [newer.id, seaclip.id]
        assert after.version is not None and after.version.id != ensemble_id
        assert sorted(j.inputs["model_version_id"] for j in refresh) == sorted(
            after.stored_version_ids
        )
        assert all("image_ids" not in j.inputs for j in refresh)  # every image
        assert (
            after.label()
            == f"Ensemble #{after.version.id} (SeaFeats #{newer.id} + SeaCLIP #{seaclip.id})"
        )
        new_id = after.version.id
    _expect_all_agree(_what_every_consumer_answers(jobs_env), new_id, [newer.id, seaclip.id])


def test_serving_rule_prefers_a_promoted_ensemble_then_the_pair_then_one_model(
    jobs_env: JobsEnv, tmp_path: Path
) -> None:
    pid = jobs_env.survey.project_id
    factory = jobs_env.api.app.state.sessionmaker
    with factory() as session:
        assert serving(session, pid).rule == "no active model"
        assert serving(session, pid).describe().label == "no model yet"
    seafeats, seaclip = _versions(
        jobs_env, tmp_path, ("seafeats", "active"), ("seaclip", "candidate")
    )
    with factory() as session:
        one = serving(session, pid)
        assert (one.version and one.version.id, one.member_ids) == (seafeats.id, [seafeats.id])
        ensemble = registry.create_ensemble(session, pid, [seaclip.id, seafeats.id], None)
        registry.promote(session, ensemble, None)
        promoted = serving(session, pid)
        assert promoted.rule == "the promoted ensemble"
        assert promoted.version is not None and promoted.version.id == ensemble.id
        assert promoted.member_ids == [seaclip.id, seafeats.id]
        # Promoting a model outside the active ensemble retires it: the model answers.
        other = add_model_version(
            session, jobs_env.api.app.state.storage, tmp_path, pid, kind="seafeats", seed=9
        )
        registry.promote(session, other, None)
        after = serving(session, pid)
        assert after.rule == "the one active model" and after.member_ids == [other.id]
        assert session.get(ModelVersion, ensemble.id).status == "retired"  # type: ignore[union-attr]
