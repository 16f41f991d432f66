"""Changes of what serves a project: the rule that promotes a new version after a
training, and promote, roll back or a new ensemble by hand. Each change is a registry
write followed by the one prediction refresh, so every screen follows."""

from __future__ import annotations

from collections.abc import Sequence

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


# The corrections check scores both models on at most this many of the newest corrected
# images: enough cells to see a fine-tune that did not take them in, at a bounded cost.
CHECK_IMAGES = 40

Truth = dict[int, dict[tuple[int, int], int]]


def _cells(version: ModelVersion) -> set[tuple[int, int, int, int]]:
    """(image, row, col, label) of the reviewed cells the version's training used."""
    return {
        (int(i), int(r), int(c), int(lab))
        for i, r, c, lab in (version.training_set or {}).get("cells", [])
    }


def new_corrections(candidate: ModelVersion, baseline: ModelVersion | None) -> Truth:
    """The reviewed cells the candidate learnt from and the baseline never saw (a label
    changed since counts as new), on the newest ``CHECK_IMAGES`` images, by image."""
    seen = _cells(baseline) if baseline is not None else set()
    truth: Truth = {}
    for image, row, col, label in sorted(_cells(candidate) - seen):
        truth.setdefault(image, {})[(row, col)] = label
    return {i: truth[i] for i in sorted(truth)[-CHECK_IMAGES:]}


def decide_unscored(
    fine_tuned: bool,
    corrections: int,
    check: tuple[float, float] | None,
    margin_points: float,
    advice: str,
) -> tuple[bool, str, str]:
    """(promote, reason, what next) when no image set aside for scoring is reviewed yet.

    ``fine_tuned``: the candidate continued from the active model; ``corrections``: the
    reviewed cells it learnt from that the active model never saw; ``check``: both
    models' F1 (candidate, active) on those cells. A fine-tune that beats the active
    model there by the margin (it took the corrections in) is promoted unscored: on
    simulated first review batches (``bench/promotion_rule.py``) this left a better map
    more often than promoting every fine-tune, as often as cross-validation (which costs
    two extra trainings), while keeping the candidate changed nothing. Either way the
    advice names the image to review so the next training is scored."""
    if check is None or not fine_tuned or corrections <= 0:
        why = (
            "it was not fine-tuned from the active model"
            if not fine_tuned
            else "it learnt from no reviewed cell the active model did not see"
        )
        return False, f"nothing to score it on yet, and {why}", f"{advice}, or promote it by hand"
    candidate_f1, active_f1 = check
    gain = 100.0 * (candidate_f1 - active_f1)
    on = (
        f"on the {corrections} cells reviewed since the active model it scores F1 "
        f"{100 * candidate_f1:.1f} vs {100 * active_f1:.1f} ({gain:+.1f} points)"
    )
    if gain >= margin_points:
        return (
            True,
            f"not scored yet (no image marked for scoring is reviewed): a fine-tune of the "
            f"active model that took your corrections in ({on})",
            f"{advice}; if the map got worse, roll back on the Models page",
        )
    return (
        False,
        f"nothing to score it on yet, and it did not take your corrections in ({on}, "
        f"needs {margin_points:+g})",
        f"{advice}, or promote it by hand",
    )
