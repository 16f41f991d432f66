"""What follows a successful training, decided in one place: the first-model rule, the
held-out scoring, the promotion decision, and the prediction refresh.

* The first model of its kind in a project becomes active at once, so the project is
  useful on day one (off with ``SEAGRASS_AUTO_PROMOTE_FIRST_MODEL=false``).
* Otherwise the new version and the active one of its kind are scored on the held-out
  reviewed cells that neither was trained on; it is promoted when it wins by the
  policy's margin and the policy allows. Without such cells
  ``app.flows.promotion.decide_unscored`` decides (a fine-tune of the active model that
  beats it on the new corrections is promoted), and the outcome says which image to
  review so the next training is scored.
* After any promotion, stored predictions are refreshed to what serves the project.
* Then the retraining policy's trigger runs again: reviews saved while it trained may
  already make the next training due.

The outcome is stored in the version's ``metrics["held_out_eval"]`` (``decision``,
``reason``, ``what_next``) and summarised in the training job's result.
"""

from __future__ import annotations

import logging
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.db import utcnow
from app.flows import notify
from app.flows.evaluation import score_version, trained_on
from app.flows.predicting import refresh_predictions
from app.flows.promotion import decide_promotion, decide_unscored, new_corrections
from app.flows.retrain_trigger import evaluate_trigger
from app.images.models import Image
from app.jobs.models import Job, JobState
from app.modelversions import service as registry
from app.modelversions.models import ModelVersion
from app.projects.models import Project
from app.queue import QueueClient
from app.retraining import service as retraining
from app.retraining.models import RetrainingPolicy

log = logging.getLogger(__name__)


def on_training_succeeded(
    factory: sessionmaker[Session],
    job_id: int,
    settings: Settings,
    queue: QueueClient | None = None,
    refresh: bool = True,
) -> dict[str, Any] | None:
    """Apply the rules above to training job ``job_id``; returns the stored evaluation
    (None when the job is not a succeeded training). ``refresh=False`` leaves the
    prediction refresh to the caller (the Train chain predicts at its end). Then, in
    whatever state the job ended, the project's webhooks are told its outcome. Never
    raises: a finished training must not turn into a broken task because scoring failed."""
    evaluation = None
    try:
        with factory() as session:
            evaluation = _decide(session, job_id, settings, queue, refresh)
    except Exception:
        log.exception("deciding on the model of training job %s failed", job_id)
    notify.training_finished(factory, job_id, evaluation, settings, queue)
    _next_retraining(factory, job_id, settings, queue)
    return evaluation


def _next_retraining(
    factory: sessionmaker[Session], job_id: int, settings: Settings, queue: QueueClient | None
) -> None:
    """Reviews saved while a training ran counted for the next one: start it now if they
    pass the threshold. Only after a success: a failed or cancelled training waits for
    the next save (or Retrain now), so a failing one does not restart itself forever."""
    try:
        with factory() as session:
            job = session.get(Job, job_id)
            if job is None or job.state != JobState.succeeded.value:
                return
            project = session.get(Project, job.project_id)
            if project is not None:
                evaluate_trigger(session, project, settings, queue, user_id=job.created_by)
    except Exception:
        log.exception("starting the next retraining after job %s failed", job_id)


def _decide(
    session: Session, job_id: int, settings: Settings, queue: QueueClient | None, refresh: bool
) -> dict[str, Any] | None:
    job = session.get(Job, job_id)
    if (
        job is None
        or job.state != JobState.succeeded.value
        or job.kind not in retraining.TRAIN_KINDS.values()
    ):
        return None
    version_id = (job.result or {}).get("model_version_id")
    version = session.get(ModelVersion, version_id) if version_id is not None else None
    project = session.get(Project, job.project_id)
    if version is None or project is None:
        return None
    policy = retraining.get_policy(session, project.id)
    baseline = registry.active_version_of_kind(session, project.id, version.kind)
    if baseline is None and settings.auto_promote_first_model:
        evaluation = {
            "evaluated_at": utcnow().isoformat(),
            "first_model": True,
            "decision": "promoted",
            "reason": f"the project's first {version.kind} model",
            "what_next": "",
        }
    else:
        evaluation = _score(session, project, settings, policy, version, baseline)
    promoted = evaluation["decision"] == "promoted"
    if promoted:
        version.note = f"promoted automatically: {evaluation['reason']}"
        registry.promote(session, version, None)
    else:
        version.note = f"not promoted: {evaluation['reason']}" + (
            f"; {evaluation['what_next']}" if evaluation["what_next"] else ""
        )
    # Fresh objects: JSON columns are compared by value against what was loaded.
    version.metrics = {**(version.metrics or {}), "held_out_eval": dict(evaluation)}
    session.commit()
    summary: dict[str, Any] = {
        "held_out_decision": evaluation["decision"],
        "decision_reason": evaluation["reason"],
        "what_next": evaluation["what_next"],
    }
    if promoted:
        summary["auto_promoted"] = True
    if promoted and refresh:
        predict_ids = refresh_predictions(
            session, project.id, job.created_by, settings, queue=queue
        )
        if predict_ids:
            summary["predict_job_ids"] = predict_ids
    job.result = {**(job.result or {}), **summary}
    session.commit()
    return evaluation


def _score(
    session: Session,
    project: Project,
    settings: Settings,
    policy: RetrainingPolicy,
    version: ModelVersion,
    baseline: ModelVersion | None,
) -> dict[str, Any]:
    """Score ``version`` next to ``baseline`` on the held-out cells and decide."""
    held = retraining.held_out_image_ids(session, project.id, policy.held_out_share)
    seen = trained_on(session, version) | (
        trained_on(session, baseline) if baseline is not None else set()
    )
    evaluation: dict[str, Any] = {
        "evaluated_at": utcnow().isoformat(),
        "held_out_share": policy.held_out_share,
        "held_out_images": len(held),
        "image_ids": held,
        "trained_on_held_out": sorted(seen & set(held)),
        "margin_f1_points": policy.promote_margin_f1_points,
        "what_next": "",
    }
    truth = retraining.held_out_truth(session, [i for i in held if i not in seen])
    if not any(truth.values()):
        return _unscored(session, project, settings, policy, version, baseline, evaluation)
    evaluation["candidate"] = score_version(session, project, version, truth, settings)
    evaluation["held_out_cells"] = evaluation["candidate"]["cells"]
    baseline_f1 = None
    if baseline is not None:
        evaluation["active"] = score_version(session, project, baseline, truth, settings)
        baseline_f1 = float(evaluation["active"]["f1"])
        baseline.metrics = {
            **(baseline.metrics or {}),
            "held_out_eval": {
                "evaluated_at": evaluation["evaluated_at"],
                "against_candidate": version.id,
                "scores": evaluation["active"],
            },
        }
    promote, reason = decide_promotion(
        float(evaluation["candidate"]["f1"]), baseline_f1, policy.promote_margin_f1_points
    )
    what_next = (
        ""
        if promote
        else "more reviewed cells may make the next training better; or promote it by hand"
    )
    return _gate(evaluation, policy, promote, reason, what_next)


def _unscored(
    session: Session,
    project: Project,
    settings: Settings,
    policy: RetrainingPolicy,
    version: ModelVersion,
    baseline: ModelVersion | None,
    evaluation: dict[str, Any],
) -> dict[str, Any]:
    """Decide without held-out cells: a fine-tune of the active model is checked on the
    corrections it learnt from and the active model never saw."""
    advice = retraining.held_out_advice(session, project.id, policy.held_out_share)
    fine_tuned = baseline is not None and version.parent_id == baseline.id
    present = set(session.scalars(select(Image.id).where(Image.project_id == project.id)))
    corrections = {
        i: {
            (r, c): lab
            for (r, c), lab in found.items()
            if r < project.grid_rows and c < project.grid_cols
        }
        for i, found in new_corrections(version, baseline).items()
        if i in present
    }
    cells = sum(len(c) for c in corrections.values())
    check = None
    if fine_tuned and cells and baseline is not None:
        ours = score_version(session, project, version, corrections, settings)
        theirs = score_version(session, project, baseline, corrections, settings)
        check = (float(ours["f1"]), float(theirs["f1"]))
        evaluation["corrections_check"] = {"cells": cells, "candidate": ours, "active": theirs}
    promote, reason, what_next = decide_unscored(
        fine_tuned, cells, check, policy.promote_margin_f1_points, advice
    )
    evaluation.update(scored=False, fine_tuned_from_active=fine_tuned, advice=advice)
    return _gate(evaluation, policy, promote, reason, what_next)


def _gate(
    evaluation: dict[str, Any],
    policy: RetrainingPolicy,
    promote: bool,
    reason: str,
    what_next: str,
) -> dict[str, Any]:
    """The decision as the policy allows it (frozen, or automatic promotion off). An
    unscored decision keeps its advice on what to review, so scoring can start."""
    unscored = evaluation.get("scored") is False
    blocked = ""
    if promote and policy.frozen:
        promote, reason = False, f"the policy is frozen, although {reason}"
        blocked = "unfreeze the retraining policy or promote it by hand"
    elif promote and not policy.auto_promote:
        promote, reason = False, f"automatic promotion is off, although {reason}"
        blocked = "turn on automatic promotion in the retraining policy or promote it by hand"
    if blocked:
        advice = evaluation.get("advice", "")
        what_next = f"{blocked}; {advice}" if unscored and advice else blocked
    evaluation.update(decision="promoted" if promote else "kept", reason=reason)
    evaluation["what_next"] = what_next
    return evaluation
