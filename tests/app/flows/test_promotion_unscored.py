"""What a training's outcome is when no image set aside for scoring is reviewed yet: a
fine-tune of the active model on new corrections is promoted, anything else stays a
candidate, and either way the outcome says which image to review so the next training
is scored (the review queue shows it first)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from app.config import Settings, get_settings
from app.db import utcnow
from app.flows.after_training import on_training_succeeded
from app.flows.promotion import decide_unscored
from app.jobs.models import Job
from app.modelversions.models import ModelVersion
from app.retraining import service as retraining
from tests.app.conftest import JobsEnv
from tests.support.factories import add_model_version

ADVICE = "review the image marked for scoring (x.jpg; the review queue shows it first)"


def version(id: int, parent: int | None, cells: int) -> ModelVersion:
    return ModelVersion(
        id=id, parent_id=parent, training_set={"cells": [[1, 0, c, 1] for c in range(cells)]}
    )


def test_the_rule_promotes_only_a_fine_tune_on_new_corrections() -> None:
    active = version(1, None, 4)
    promote, reason, what_next = decide_unscored(version(2, 1, 36), active, ADVICE)
    assert promote is True
    assert "fine-tuned on 32 more reviewed cells" in reason and "not scored yet" in reason
    assert what_next.startswith(ADVICE) and "roll back" in what_next
    for candidate, why in (
        (version(3, None, 36), "not fine-tuned from the active model"),
        (version(4, 1, 4), "no reviewed cell the active model did not see"),
    ):
        promote, reason, what_next = decide_unscored(candidate, active, ADVICE)
        assert promote is False and why in reason and reason.startswith("nothing to score")
        assert what_next == f"{ADVICE}, or promote it by hand"
    assert decide_unscored(version(5, None, 3), None, ADVICE)[0] is False


@pytest.fixture
def env(
    jobs_env: JobsEnv, settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> Iterator[JobsEnv]:
    """A worker's settings: this test's files and broker."""
    for key, value in {
        "SEAGRASS_DATA_DIR": str(settings.data_dir),
        "SEAGRASS_DATABASE_URL": settings.database_url,
        "SEAGRASS_STORAGE_DIR": str(settings.storage_dir),
        "SEAGRASS_BROKER_URL": "",
        "SEAGRASS_BROKER_DIR": str(jobs_env.broker_dir),
    }.items():
        monkeypatch.setenv(key, value)
    get_settings.cache_clear()
    yield jobs_env
    get_settings.cache_clear()


def _outcome(env: JobsEnv, tmp_path: Path, *, fine_tune: bool) -> tuple[dict[str, Any], int]:
    """Train-like outcome of a candidate next to an active SeaFeats, nothing reviewed
    among the images set aside for scoring; (evaluation, candidate id)."""
    factory = env.api.app.state.sessionmaker
    store = env.api.app.state.storage
    pid = env.survey.project_id
    with factory() as session:
        held = retraining.held_out_set(session, pid)
        trained = [i for i in env.survey.image_ids if i not in held]
        active = add_model_version(session, store, tmp_path, pid, status="active")
        active.promoted_at = utcnow()
        active.training_set = {"images": [[i, "", 1] for i in trained], "cells": []}
        candidate = add_model_version(session, store, tmp_path, pid, seed=1)
        candidate.parent_id = active.id if fine_tune else None
        candidate.training_set = {
            "images": [[i, "", 1] for i in trained],
            "cells": [[trained[0], 0, c, 1] for c in range(4)],
        }
        job = Job(
            project_id=pid,
            kind="train_seafeats",
            state="succeeded",
            inputs={},
            result={"model_version_id": candidate.id},
        )
        session.add(job)
        session.commit()
        job_id, candidate_id = job.id, candidate.id
    evaluation = on_training_succeeded(factory, job_id, get_settings(), refresh=False)
    assert evaluation is not None
    return evaluation, candidate_id


def test_a_fine_tune_is_promoted_unscored_and_says_what_to_review(
    env: JobsEnv, tmp_path: Path
) -> None:
    with env.api.app.state.sessionmaker() as session:
        held = retraining.held_out_set(session, env.survey.project_id)
    assert held  # 4 photos: 1 at least is marked for scoring
    evaluation, candidate_id = _outcome(env, tmp_path, fine_tune=True)
    assert evaluation["decision"] == "promoted", evaluation
    assert evaluation["scored"] is False and evaluation["new_reviewed_cells"] == 4
    assert "review" in evaluation["what_next"] and "marked for scoring" in evaluation["what_next"]
    with env.api.app.state.sessionmaker() as session:
        promoted = session.get(ModelVersion, candidate_id)
        assert promoted is not None and promoted.status == "active"
        assert "not scored yet" in (promoted.note or "")


def test_a_candidate_kept_unscored_names_the_image_to_review(env: JobsEnv, tmp_path: Path) -> None:
    evaluation, candidate_id = _outcome(env, tmp_path, fine_tune=False)
    assert evaluation["decision"] == "kept"
    assert "not fine-tuned from the active model" in evaluation["reason"]
    assert "marked for scoring" in evaluation["what_next"]
    with env.api.app.state.sessionmaker() as session:
        kept = session.get(ModelVersion, candidate_id)
        assert kept is not None and kept.status == "candidate"
        assert "review " in (kept.note or "") and "marked for scoring" in (kept.note or "")


def test_a_frozen_policy_keeps_the_fine_tune_but_still_says_what_to_review(
    env: JobsEnv, tmp_path: Path
) -> None:
    response = env.api.client.put(
        f"{env.base}/retraining-policy", json={"frozen": True}, headers=env.owner
    )
    assert response.status_code == 200, response.text
    evaluation, _ = _outcome(env, tmp_path, fine_tune=True)
    assert evaluation["decision"] == "kept" and "frozen" in evaluation["reason"]
    assert evaluation["what_next"].startswith("unfreeze")
    assert "marked for scoring" in evaluation["what_next"]
