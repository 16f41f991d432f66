"""One Train through a real worker on a real broker: from a fresh tagged project to a
prediction for every image, without CLIP weights (SeaCLIP skipped, said why, no failed
job) and with the suite's tiny CLIP (the SeaFeats + SeaCLIP ensemble serves, and newly
uploaded photos carry both models' grids for the review queue)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import select

from app.config import get_settings
from app.flows.predicting import on_images_uploaded
from app.flows.recipe import plan_recipe
from app.images.models import Image
from app.jobs import service as jobs
from app.jobs.models import Job
from app.jobs.params import TrainRecipeParams
from app.modelversions.models import ModelVersion
from app.predictions.models import Prediction
from app.projects.models import Project
from app.review.service import rank_images
from app.serving.service import serving
from tests.support.factories import make_project
from tests.support.worker import WorkerProcess, wait_for
from tests.worker.conftest import Stack

pytestmark = [pytest.mark.redis, pytest.mark.slow, pytest.mark.timeout(400)]

TINY = {"epochs": 1, "patch_size": 32, "batch_size": 8}
RECIPE = TrainRecipeParams.model_validate(
    {"simclr": TINY, "seafeats": TINY, "seaclip": TINY, "pseudo_label": {"patch_size": 32}}
).model_dump(mode="json", exclude_none=True)
# SimCLR on request: SeaFeats then starts from the encoder the chain pretrains first.
WITH_SIMCLR = TrainRecipeParams.model_validate(
    {**RECIPE, "seafeats": {**TINY, "init": "simclr"}}
).model_dump(mode="json", exclude_none=True)
FINISHED = ("succeeded", "failed", "cancelled")
NO_WEIGHTS = "/nonexistent/clip-weights.pt"


@pytest.fixture
def no_clip(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """This process sees no CLIP weights (a tag that is not installed)."""
    monkeypatch.setenv("SEAGRASS_CLIP_PRETRAINED", NO_WEIGHTS)
    get_settings.cache_clear()
    yield
    get_settings.cache_clear()


@pytest.fixture
def with_clip(stack: Stack, monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """This process sees the workers' tiny CLIP."""
    monkeypatch.setenv("SEAGRASS_CLIP_MODEL", str(stack.clip[0]))
    monkeypatch.setenv("SEAGRASS_CLIP_PRETRAINED", str(stack.clip[1]))
    get_settings.cache_clear()
    yield
    get_settings.cache_clear()


def _train(
    stack: Stack, worker: WorkerProcess, project_id: int, recipe: dict[str, Any] = RECIPE
) -> Job:
    with stack.factory() as session:
        chain = jobs.submit_job(
            session, stack.queue, project_id=project_id, kind="train", inputs=recipe, user_id=None
        )
        # Pressing twice answers with the chain already queued or running.
        with pytest.raises(jobs.JobConflict) as conflict:
            jobs.submit_job(
                session,
                stack.queue,
                project_id=project_id,
                kind="train",
                inputs=recipe,
                user_id=None,
            )
        assert conflict.value.existing.id == chain.id
    done = wait_for(stack.factory, chain.id, lambda j: j.state in FINISHED, 300, None, worker)
    assert done.state == "succeeded", f"{done.error}\n{worker.text()[-3000:]}"
    return done


def _steps(chain: Job) -> dict[str, dict[str, Any]]:
    assert chain.result is not None
    return {s["step"]: s for s in chain.result["plan"]["steps"]}


def _assert_every_image_predicted(stack: Stack, project_id: int) -> list[int]:
    with stack.factory() as session:
        answer = serving(session, project_id)
        assert answer.version is not None
        images = set(session.scalars(select(Image.id).where(Image.project_id == project_id)))
        for version_id in answer.stored_version_ids:
            have = set(
                session.scalars(
                    select(Prediction.image_id).where(Prediction.model_version_id == version_id)
                )
            )
            assert have == images, f"version {version_id} misses {images - have}"
        failed = session.scalars(
            select(Job).where(Job.project_id == project_id, Job.state != "succeeded")
        )
        assert [(j.id, j.kind, j.state, j.error) for j in failed] == []
        return answer.stored_version_ids


def test_train_without_clip_weights_skips_seaclip_and_predicts_every_image(
    stack: Stack, tmp_path: Path, no_clip: None
) -> None:
    with stack.factory() as session:
        survey = make_project(session, stack.store, tmp_path, images=4, seed=3, name="No CLIP")
        plan = plan_recipe(session, survey.project_id, get_settings())
    before = {s.step: s for s in plan.steps}
    # Said before it starts, in plain words, with how to add the weights.
    assert not before["seaclip"].run and before["seaclip"].why.startswith("skipped: ")
    assert "weights import" in (plan.notice_how or "")
    assert "SeaCLIP will be skipped" in plan.summary
    # SeaFeats starts from EfficientNet-Lite0's ImageNet weights: no SimCLR pretext.
    assert not before["simclr"].run and "ImageNet weights" in (before["simclr"].detail or "")
    env = {**stack.env(), "SEAGRASS_CLIP_PRETRAINED": NO_WEIGHTS}
    worker = WorkerProcess(env, stack.root / "no-clip.log", pool="solo").wait_ready()
    try:
        chain = _train(stack, worker, survey.project_id)
    finally:
        worker.discard()
    steps = _steps(chain)
    assert [s for s, v in steps.items() if v["run"]] == ["seafeats", "predict"]
    assert all(steps[s]["state"] == "succeeded" for s in ("seafeats", "predict"))
    assert steps["seaclip"]["why"] == before["seaclip"].why  # and after
    assert chain.result is not None and "SeaFeats #" in chain.result["summary"]
    (only,) = _assert_every_image_predicted(stack, survey.project_id)
    assert chain.result["serving"]["version_id"] == only


def test_train_with_tiny_clip_serves_the_ensemble_and_new_photos_carry_both_models(
    stack: Stack, worker: WorkerProcess, tmp_path: Path, with_clip: None
) -> None:
    with stack.factory() as session:
        survey = make_project(session, stack.store, tmp_path, images=4, seed=4, name="CLIP")
        asked = TrainRecipeParams.model_validate(WITH_SIMCLR)
        steps = plan_recipe(session, survey.project_id, get_settings(), asked).steps
        assert all(s.run for s in steps), steps
    chain = _train(stack, worker, survey.project_id, WITH_SIMCLR)
    steps = _steps(chain)
    assert all(s["state"] == "succeeded" for s in steps.values()), steps
    with stack.factory() as session:
        trained = session.get(Job, steps["seafeats"]["job_id"])
        assert trained is not None and trained.result is not None
        version = session.get(ModelVersion, trained.result["model_version_id"])
        assert version is not None
        pretrain = steps["simclr"]["job_id"]
        assert version.hyperparameters["init"] == f"simclr job {pretrain}"
        assert version.hyperparameters["backbone"] == "efficientnet_lite0"
    stored = _assert_every_image_predicted(stack, survey.project_id)
    with stack.factory() as session:
        answer = serving(session, survey.project_id)
        assert answer.version is not None and answer.version.kind == "ensemble"
        assert answer.kinds == ["seafeats", "seaclip"] and len(stored) == 3
        # A new photo is predicted by the ensemble and by each member.
        extra = make_project(session, stack.store, tmp_path / "extra", images=1, seed=11)
        image = session.get(Image, extra.image_ids[0])
        assert image is not None
        image.project_id = survey.project_id
        session.commit()
        queued = on_images_uploaded(
            session, survey.project_id, [image.id], None, stack.queue.settings, stack.queue
        )
    assert len(queued) == 3
    for job_id in queued:
        done = wait_for(stack.factory, job_id, lambda j: j.state in FINISHED, 60, None, worker)
        assert done.state == "succeeded", done.error
    with stack.factory() as session:
        project = session.get(Project, survey.project_id)
        assert project is not None
        ranked, models = rank_images(session, project, "entropy", 6)
        assert set(models) == {"seafeats", "seaclip", "ensemble"}
        new = next(r for r in ranked if r.image_id == image.id)
        assert all(set(c.labels_by_kind) >= {"seafeats", "seaclip"} for c in new.cells)
