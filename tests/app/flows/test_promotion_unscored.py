"""What a training's outcome is when no image set aside for scoring is reviewed yet: a
fine-tune of the active model on new corrections is promoted, anything else stays a
candidate, and either way the outcome says which image to review so the next training
is scored (the review queue shows it first)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from app.config import get_settings
from app.db import utcnow
from app.flows.after_training import on_training_succeeded
from app.flows.promotion import CHECK_IMAGES, decide_unscored, new_corrections
from app.jobs.models import Job
from app.modelversions.models import ModelVersion
from app.retraining import service as retraining
from tests.app.conftest import JobsEnv
from tests.support.factories import add_model_version

ADVICE = "review the image marked for scoring (x.jpg; the review queue shows it first)"


def version(id: int, parent: int | None, cells: list[tuple[int, int, int, int]]) -> ModelVersion:
    return ModelVersion(id=id, parent_id=parent, training_set={"cells": [list(c) for c in cells]})


def test_new_corrections_are_the_cells_the_active_model_never_saw() -> None:
    active = version(1, None, [(5, 0, 0, 1), (5, 0, 1, 2)])
    # Image 5's (0, 1) relabelled, (1, 1) added; image 7 newly reviewed.
    candidate = version(2, 1, [(5, 0, 0, 1), (5, 0, 1, 3), (5, 1, 1, 0), (7, 0, 0, 2)])
    assert new_corrections(candidate, active) == {5: {(0, 1): 3, (1, 1): 0}, 7: {(0, 0): 2}}
    assert new_corrections(candidate, None)[5] == {(0, 0): 1, (0, 1): 3, (1, 1): 0}
    many = version(3, 1, [(i, 0, 0, 1) for i in range(CHECK_IMAGES + 5)])
    assert sorted(new_corrections(many, version(1, None, []))) == list(range(5, CHECK_IMAGES + 5))


def test_the_rule_promotes_a_fine_tune_that_took_the_corrections_in() -> None:
    promote, reason, what_next = decide_unscored(True, 32, (0.62, 0.41), 1.0, ADVICE)
    assert promote is True and "not scored yet" in reason
    assert "on the 32 cells reviewed since the active model it scores F1 62.0 vs 41.0" in reason
    assert what_next.startswith(ADVICE) and "roll back" in what_next
    for args, why in (
        ((True, 32, (0.415, 0.41), 1.0), "did not take your corrections in"),
        ((False, 32, None, 1.0), "not fine-tuned from the active model"),
        ((True, 0, None, 1.0), "no reviewed cell the active model did not see"),
    ):
        promote, reason, what_next = decide_unscored(*args, ADVICE)  # type: ignore[arg-type]
        assert promote is False and why in reason and reason.startswith("nothing to score")
        assert what_next == f"{ADVICE}, or promote it by hand"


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
            # Two cells in the grid; one outside it (a grid changed since) counts not.
            "cells": [[trained[0], 0, 0, 1], [trained[0], 0, 1, 1], [trained[0], 0, 99, 1]],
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


def _policy(env: JobsEnv, **body: Any) -> None:
    response = env.api.client.put(f"{env.base}/retraining-policy", json=body, headers=env.owner)
    assert response.status_code == 200, response.text


def test_a_fine_tune_that_took_the_corrections_in_is_promoted_unscored(
    env: JobsEnv, tmp_path: Path
) -> None:
    with env.api.app.state.sessionmaker() as session:
        held = retraining.held_out_set(session, env.survey.project_id)
    assert held  # 4 photos: 1 at least is marked for scoring
    # Untrained models here: any check passes with this margin; the margin is the
    # unit test's.
    _policy(env, promote_margin_f1_points=-100)
    evaluation, candidate_id = _outcome(env, tmp_path, fine_tune=True)
    assert evaluation["decision"] == "promoted", evaluation
    assert evaluation["scored"] is False and evaluation["fine_tuned_from_active"] is True
    check = evaluation["corrections_check"]
    assert check["cells"] == 2 and check["candidate"]["cells"] == 2
    assert check["active"]["model_version_id"] != check["candidate"]["model_version_id"]
    assert "marked for scoring" in evaluation["what_next"]
    with env.api.app.state.sessionmaker() as session:
        promoted = session.get(ModelVersion, candidate_id)
        assert promoted is not None and promoted.status == "active"
        assert "not scored yet" in (promoted.note or "")


def test_a_fine_tune_that_did_not_take_them_in_is_kept_and_says_what_to_review(
    env: JobsEnv, tmp_path: Path
) -> None:
    _policy(env, promote_margin_f1_points=100)
    evaluation, candidate_id = _outcome(env, tmp_path, fine_tune=True)
    assert evaluation["decision"] == "kept"
    assert "did not take your corrections in" in evaluation["reason"]
    assert "marked for scoring" in evaluation["what_next"]
    with env.api.app.state.sessionmaker() as session:
        kept = session.get(ModelVersion, candidate_id)
        assert kept is not None and kept.status == "candidate"
        assert "review " in (kept.note or "") and "marked for scoring" in (kept.note or "")


def test_a_candidate_trained_afresh_is_kept_unscored(env: JobsEnv, tmp_path: Path) -> None:
    evaluation, _ = _outcome(env, tmp_path, fine_tune=False)
    assert evaluation["decision"] == "kept" and "corrections_check" not in evaluation
    assert "not fine-tuned from the active model" in evaluation["reason"]
    assert "marked for scoring" in evaluation["what_next"]


def test_a_frozen_policy_keeps_the_fine_tune_but_still_says_what_to_review(
    env: JobsEnv, tmp_path: Path
) -> None:
    _policy(env, frozen=True, promote_margin_f1_points=-100)
    evaluation, _ = _outcome(env, tmp_path, fine_tune=True)
    assert evaluation["decision"] == "kept" and "frozen" in evaluation["reason"]
    assert evaluation["what_next"].startswith("unfreeze")
    assert "marked for scoring" in evaluation["what_next"]
