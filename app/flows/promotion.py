"""Changes of what serves a project: the rule that promotes a new version after a
training, and promote, roll back or a new ensemble by hand. Each change is a registry
write followed by the one prediction refresh, so every screen follows."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy.orm import Session

from app.config import Settings
from app.flows import notify
from app.flows.predicting import refresh_predictions
from app.modelversions import service as registry
from app.modelversions.models import ModelVersion


def promote(
    session: Session, version: ModelVersion, user_id: int | None, settings: Settings
) -> ModelVersion:
    promoted = registry.promote(session, version, user_id)
    refresh_predictions(session, promoted.project_id, user_id, settings)
    notify.model_promoted(session, promoted, "by hand", user_id, settings)
    return promoted


def rollback(
    session: Session, project_id: int, kind: str, user_id: int | None, settings: Settings
) -> ModelVersion:
    restored = registry.rollback(session, project_id, kind, user_id)
    refresh_predictions(session, project_id, user_id, settings)
    notify.model_promoted(session, restored, "rollback", user_id, settings)
    return restored


def create_ensemble(
    session: Session,
    project_id: int,
    component_ids: Sequence[int],
    user_id: int | None,
    settings: Settings,
) -> ModelVersion:
    """A candidate ensemble; it serves once promoted (or when it is the pair that the
    active SeaFeats and SeaCLIP form), so predictions follow only then."""
    ensemble = registry.create_ensemble(session, project_id, component_ids, user_id)
    refresh_predictions(session, project_id, user_id, settings)
    return ensemble


def decide_promotion(
    candidate_f1: float, baseline_f1: float | None, margin_points: float
) -> tuple[bool, str]:
    """Promote when the candidate's held-out F1 (0..1) beats the baseline's by at least
    ``margin_points`` F1 points; without a baseline there is nothing to beat here."""
    if baseline_f1 is None:
        return False, "no active model to compare with"
    gain = 100.0 * (candidate_f1 - baseline_f1)
    if gain >= margin_points:
        return True, (
            f"held-out F1 {100 * candidate_f1:.2f} vs {100 * baseline_f1:.2f} "
            f"(+{gain:.2f} points, margin {margin_points:g})"
        )
    return False, (
        f"held-out F1 {100 * candidate_f1:.2f} vs {100 * baseline_f1:.2f} "
        f"({gain:+.2f} points, needs {margin_points:+g})"
    )


def reviewed_cells_in(version: ModelVersion) -> int:
    """How many reviewed cells the version's training used (its training snapshot)."""
    return len((version.training_set or {}).get("cells", []))


def decide_unscored(
    candidate: ModelVersion, baseline: ModelVersion | None, advice: str
) -> tuple[bool, str, str]:
    """(promote, reason, what next) when no image set aside for scoring is reviewed yet.

    A fine-tune of the active model on more reviewed cells than that model saw is
    promoted unscored: on simulated first review batches (``bench/promotion_rule.py``)
    it made the map better on unseen cells far more often than worse, while keeping it
    changed nothing and scoring by cross-validation cost two extra trainings for the
    same choice. Anything else (trained from scratch, or no new cells) stays a
    candidate. Either way the reason says which image to review so the next training
    is scored, and ``advice`` names it."""
    if baseline is None:
        return False, "no active model to compare with", advice
    new_cells = reviewed_cells_in(candidate) - reviewed_cells_in(baseline)
    if candidate.parent_id == baseline.id and new_cells > 0:
        return (
            True,
            f"not scored yet (no image marked for scoring is reviewed): it is the active "
            f"model fine-tuned on {new_cells} more reviewed cells, which in simulated surveys "
            "made maps better far more often than worse",
            f"{advice}; if the map got worse, roll back on the Models page",
        )
    why = (
        "it was not fine-tuned from the active model"
        if candidate.parent_id != baseline.id
        else "it learnt from no reviewed cell the active model did not see"
    )
    return False, f"nothing to score it on yet, and {why}", f"{advice}, or promote it by hand"


def unscored_evaluation(candidate: ModelVersion, baseline: ModelVersion | None) -> dict[str, Any]:
    """What the stored evaluation keeps of an unscored decision's inputs."""
    return {
        "scored": False,
        "fine_tuned_from_active": baseline is not None and candidate.parent_id == baseline.id,
        "new_reviewed_cells": reviewed_cells_in(candidate)
        - (reviewed_cells_in(baseline) if baseline is not None else 0),
    }
