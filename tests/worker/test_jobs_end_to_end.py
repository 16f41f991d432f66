"""Every job kind through Redis and a real worker subprocess, on a tiny synthetic survey:
CLIP pseudo-labels, SimCLR, SeaFeats, SeaCLIP, promote, predict, evaluate, export."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select

from app.jobs import service as jobs
from app.jobs.models import Job
from app.modelversions import service as registry
from app.modelversions.models import ModelVersion
from app.predictions.models import Prediction
from app.serving.service import serving
from tests.support.factories import ROWS, make_project
from tests.support.worker import WorkerProcess, wait_for
from tests.worker.conftest import Stack

FINISHED = ("succeeded", "failed", "cancelled")

pytestmark = [pytest.mark.redis, pytest.mark.slow, pytest.mark.timeout(240)]

TRAIN = {"epochs": 2, "patch_size": 32, "batch_size": 8}


def run(
    stack: Stack,
    worker: WorkerProcess,
    project_id: int,
    kind: str,
    inputs: dict[str, Any],
    timeout_s: float = 90.0,
) -> tuple[Job, list[float]]:
    """Submit a job, watch it finish; return it and the progress values seen while running."""
    with stack.factory() as session:
        job = jobs.submit_job(
            session, stack.queue, project_id=project_id, kind=kind, inputs=inputs, user_id=None
        )
    seen: list[float] = []

    def record(row: Job) -> None:
        if row.state == "running" and (not seen or seen[-1] != row.progress):
            seen.append(row.progress)

    done = wait_for(
        stack.factory,
        job.id,
        lambda j: j.state in ("succeeded", "failed", "cancelled"),
        timeout_s,
        record,
        worker,
    )
    assert done.state == "succeeded", f"{kind}: {done.error}\n{worker.text()[-3000:]}"
    assert done.progress == 1.0 and done.finished_at is not None and done.started_at is not None
    assert seen == sorted(seen), f"{kind} progress went backwards: {seen}"
    return done, seen


def test_every_job_kind_succeeds_with_progress(
    stack: Stack, worker: WorkerProcess, tmp_path: Path
) -> None:
    with stack.factory() as session:
        survey = make_project(session, stack.store, tmp_path, images=8, reviewed=2)
    pid = survey.project_id

    pseudo, _ = run(stack, worker, pid, "pseudo_label", {"patch_size": 32})
    assert pseudo.result is not None
    assert pseudo.result["cells"] == 8 * ROWS * 3 and stack.store.exists(pseudo.result["cells_key"])

    simclr, seen = run(stack, worker, pid, "pretrain_simclr", TRAIN)
    assert simclr.result is not None and stack.store.exists(simclr.result["encoder_key"])
    assert len(seen) >= 2, seen  # progress moved while it ran

    seafeats, seen = run(
        stack, worker, pid, "train_seafeats", {**TRAIN, "init": "simclr", "batch_size": 3}
    )
    assert len(seen) >= 2, seen
    # The project's first model is promoted and predicts every image by itself.
    assert seafeats.result is not None
    sf_id = seafeats.result["model_version_id"]
    tagged = wait_for(
        stack.factory, seafeats.id, lambda j: "predict_job_ids" in (j.result or {}), 10
    )
    auto = wait_for(
        stack.factory,
        tagged.result["predict_job_ids"][0],
        lambda j: j.state in ("succeeded", "failed"),
        60,
        None,
        worker,
    )
    assert auto.state == "succeeded", auto.error
    assert auto.result == {
        "model_version_id": sf_id,
        "predicted": 8,
        "skipped_existing": 0,
        "cannot_map": 0,
        "failed": [],
    }
    seaclip, _ = run(stack, worker, pid, "train_seaclip", TRAIN)
    # What follows a training is recorded just after it succeeded.
    seaclip = wait_for(
        stack.factory, seaclip.id, lambda j: "predict_job_ids" in (j.result or {}), 10
    )
    with stack.factory() as session:
        versions = {v.kind: v for v in registry.list_versions(session, pid)}
        # The ensemble row over the two is registered when they both become active.
        assert set(versions) == {"seafeats", "seaclip", "ensemble"}
        sf = versions["seafeats"]
        assert sf.id == sf_id and sf.status == "active" and sf.job_id == seafeats.id
        # The first model of each kind becomes active: the two now serve as an ensemble.
        assert versions["seaclip"].status == "active"
        ensemble = serving(session, pid).version
        assert ensemble is not None and ensemble.components == [sf.id, versions["seaclip"].id]
        assert versions["seaclip"].hyperparameters["pseudo_label_job_id"] == pseudo.id
        assert stack.store.exists(sf.file_key or "") and sf.file_sha256 == sf.file_key
        # Photos set aside for scoring are not trained on (2 of 8 at least).
        aside = sf.training_set["set_aside_for_scoring"]
        assert aside >= 2 and sf.training_set["num_images"] == 8 - aside
        assert sf.training_set["num_reviewed_cells"] == 2 * ROWS * 3
        assert sf.hyperparameters["init"].startswith("simclr job")
    for refresh in seaclip.result["predict_job_ids"]:  # type: ignore[index]
        done = wait_for(stack.factory, refresh, lambda j: j.state in FINISHED, 60, None, worker)
        assert done.state == "succeeded", done.error

    predicted, _ = run(stack, worker, pid, "predict", {"skip_existing": False})
    assert predicted.result == {
        "model_version_id": ensemble.id,
        "predicted": 8,
        "skipped_existing": 0,
        "cannot_map": 0,
        "failed": [],
    }
    with stack.factory() as session:
        rows = list(
            session.scalars(select(Prediction).where(Prediction.model_version_id == ensemble.id))
        )
        assert len(rows) == 8  # predicting again rewrote the same rows
        assert all(len(p.probs) == ROWS and len(p.probs[0][0]) == 4 for p in rows)
        assert all(0.0 <= p.uncertainty <= 1.0 for p in rows)

    # Evaluate: the reviewed images were in the training set, so nothing is held out...
    evaluated, _ = run(stack, worker, pid, "evaluate", {"model_version_id": sf.id})
    assert evaluated.result["metrics"]["held_out_cells"] == 0  # type: ignore[index]
    # ... until a new, reviewed image arrives that the model has not seen.
    with stack.factory() as session:
        from app.labels.models import PatchLabel

        extra = make_project(session, stack.store, tmp_path / "extra", images=1, seed=9)
        from app.images.models import Image

        image = session.get(Image, extra.image_ids[0])
        assert image is not None
        image.project_id = pid
        for (row, col), label in extra.truth[image.id].items():
            session.add(PatchLabel(image_id=image.id, row=row, col=col, label=label))
        session.commit()
    evaluated, _ = run(stack, worker, pid, "evaluate", {"model_version_id": sf.id})
    metrics = evaluated.result["metrics"]  # type: ignore[index]
    assert metrics["held_out_cells"] == ROWS * 3 and metrics["cells"] == ROWS * 3
    assert 0.0 <= metrics["f1"] <= 1.0 and len(metrics["confusion_matrix"]) == 4
    with stack.factory() as session:
        version = session.get(ModelVersion, sf.id)
        assert version is not None and version.metrics["held_out"]["held_out_cells"] == ROWS * 3

    exported, _ = run(stack, worker, pid, "export", {"format": "cells"})
    text = stack.store.read_bytes(exported.result["file_key"]).decode()  # type: ignore[index]
    assert text.splitlines()[0].startswith("image") and len(text.splitlines()) == 1 + 9 * ROWS * 3

    # Re-running predict skips what is done; the new image gets its prediction.
    again, _ = run(stack, worker, pid, "predict", {})
    assert again.result["predicted"] == 1 and again.result["skipped_existing"] == 8  # type: ignore[index]
    with stack.factory() as session:
        count = session.scalar(
            select(func.count(Prediction.id)).where(Prediction.model_version_id == ensemble.id)
        )
        assert count == 9


def test_pressing_train_alone_gives_a_model_and_predictions(
    stack: Stack, worker: WorkerProcess, tmp_path: Path
) -> None:
    """A fresh project, one SeaCLIP training request: CLIP pseudo-labels are made inside
    the job, the model is registered and promoted, and every image gets predicted."""
    with stack.factory() as session:
        survey = make_project(session, stack.store, tmp_path, images=4, seed=2, name="Fresh")
    job, seen = run(stack, worker, survey.project_id, "train_seaclip", {**TRAIN, "epochs": 1})
    # The promotion is recorded just after the job has succeeded, in its own transaction.
    job = wait_for(
        stack.factory, job.id, lambda j: "auto_promoted" in (j.result or {}), 30, None, worker
    )
    assert job.result is not None and job.result["auto_promoted"] is True
    assert any(0.02 < p < 0.3 for p in seen) or len(seen) >= 2  # the labelling stage reported
    predict = wait_for(
        stack.factory,
        job.result["predict_job_ids"][0],
        lambda j: j.state in ("succeeded", "failed"),
        60,
        None,
        worker,
    )
    assert predict.state == "succeeded" and predict.result["predicted"] == 4  # type: ignore[index]
    with stack.factory() as session:
        (version,) = registry.list_versions(session, survey.project_id)
        assert version.kind == "seaclip" and version.status == "active"
        assert version.hyperparameters["pseudo_labels"]["label_counts"]
        assert stack.store.exists(version.hyperparameters["pseudo_labels"]["cells_key"])
        # Each stored prediction says how unlike the 4 training photos its image is.
        stored = list(
            session.scalars(select(Prediction).where(Prediction.model_version_id == version.id))
        )
        assert len(stored) == 4
        for row in stored:
            assert row.novelty is not None and row.novelty["status"] in ("typical", "unusual")
            # 4 photos: 1 at least is set aside for scoring, never trained on.
            assert row.novelty["models"]["seaclip"]["training_images"] < 4
