"""What a reviewer's corrections lead to, in their words: how many more reviewed images
start the next retraining, the one that runs (with how many corrections, its progress and
ETA), and what became of the last one (promoted with its held-out scores, kept and why,
failed and why, or cancelled). The review screen reads it after each save and every
screen's notice reads it, so each says the same.

"Corrections" are the distinct reviewed cells changed between a training's start and the
previous training of its kind: what it learned from that the one before did not.
"""

from __future__ import annotations

import datetime as dt
from typing import Any, Literal

from pydantic import BaseModel
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.jobs.models import FINISHED_STATES, Job, JobState
from app.modelversions.models import ModelVersion
from app.projects.models import Project
from app.retraining import service as retraining
from app.retraining.models import RetrainingMode
from ml.kinds import get_kind

State = Literal["manual", "frozen", "no_model", "waiting", "due", "running"]
_COUNTED = (JobState.queued.value, JobState.running.value, JobState.succeeded.value)
# How long a succeeded training may wait for its promotion decision before its outcome
# is shown without one.
DECIDING = dt.timedelta(minutes=3)


class RunningRetrain(BaseModel):
    job_id: int
    kind: str
    title: str
    state: str
    progress: float
    stage: str
    eta_at: dt.datetime | None
    corrections: int


class RetrainOutcome(BaseModel):
    job_id: int
    kind: str
    state: str
    # promoted, kept, failed, cancelled (or "trained" when no decision was stored).
    decision: str
    text: str
    finished_at: dt.datetime | None


class RetrainStatus(BaseModel):
    mode: str
    state: State
    # What happens next, in one sentence (the screen adds the running one's ETA).
    text: str
    reviewed_images_needed: int | None
    cells_needed: int | None
    running: RunningRetrain | None
    # Reviewed cells changed since the running (or last) training started: the next one's.
    waiting_corrections: int
    outcome: RetrainOutcome | None


def _plural(n: int, one: str, many: str | None = None) -> str:
    return f"{n} {one if n == 1 else (many or one + 's')}"


def corrections_of(session: Session, job: Job) -> int:
    """Reviewed cells changed after the previous training of the job's kind started and
    up to this job's start."""
    previous = session.scalars(
        select(Job)
        .where(
            Job.project_id == job.project_id,
            Job.kind == job.kind,
            Job.state.in_(_COUNTED),
            Job.id < job.id,
        )
        .order_by(Job.id.desc())
        .limit(1)
    ).first()
    since = previous.created_at if previous is not None else None
    cells, _, _ = retraining.counts_since(session, job.project_id, since, job.created_at)
    return cells


def _title(kind: str) -> str:
    for name, job_kind in retraining.TRAIN_KINDS.items():
        if job_kind == kind:
            return get_kind(name).title
    return kind


def _points(f1: float) -> str:
    return f"{100 * f1:.0f}"


def outcome_text(session: Session, job: Job) -> tuple[str, str]:
    """(decision, sentence) of a finished training job."""
    title = _title(job.kind)
    n = corrections_of(session, job)
    yours = f"your {_plural(n, 'correction')}" if n else "the labels so far"
    if job.state == JobState.failed.value:
        return "failed", (
            f"The retraining of {title} with {yours} failed: {job.error or 'no reason given'}. "
            "The current model still serves; your corrections are kept and count for the next one."
        )
    if job.state == JobState.cancelled.value:
        return "cancelled", (
            f"The retraining of {title} with {yours} was cancelled before it finished. "
            "The current model still serves; your corrections are kept and count for the next one."
        )
    result = job.result or {}
    decision = str(result.get("held_out_decision") or "trained")
    version_id = result.get("model_version_id")
    version = session.get(ModelVersion, version_id) if version_id is not None else None
    ev: dict[str, Any] = dict((version.metrics or {}).get("held_out_eval") or {}) if version else {}
    redone = ""
    if result.get("predict_job_ids"):
        redone = "; every photo's patch map is being redone with it"
    if decision == "promoted" and ev.get("first_model"):
        return decision, f"Your first {title} model is ready and now serves{redone}."
    new, old = ev.get("candidate") or {}, ev.get("active") or {}
    scored = isinstance(new.get("f1"), (int, float)) and isinstance(old.get("f1"), (int, float))
    images = _plural(int(ev.get("held_out_images") or 0), "held-out image")
    if decision == "promoted" and scored:
        scores = f"held-out F1 {_points(old['f1'])} -> {_points(new['f1'])}"
        return decision, f"{yours.capitalize()}: {scores}; the new {title} now serves{redone}."
    if decision == "promoted":
        # Promoted on the corrections it learnt from: say it is not scored yet, and how.
        check = ev.get("what_next") or ""
        return decision, (
            f"{yours.capitalize()}: the new {title} now serves{redone}. It is not scored "
            "yet on photos it did not learn from" + (f": {check}" if check else "") + "."
        )
    if decision == "kept" and scored:
        gain = 100 * (float(new["f1"]) - float(old["f1"]))
        how = (
            f"scored {abs(gain):.1f} F1 points lower on {images}"
            if gain < 0
            else f"scored {gain:+.1f} F1 points on {images}, short of the "
            f"{float(ev.get('margin_f1_points') or 0):g} the policy asks"
        )
        if "frozen" in str(ev.get("reason")) or "promotion is off" in str(ev.get("reason")):
            how = str(ev.get("reason"))
        advice = ev.get("what_next") or "review more of them"
        return decision, (
            f"Kept the current model: the new {title} ({yours}) {how}; {advice}. "
            "It stays on the Models screen as a candidate."
        )
    if decision == "kept":
        why = ev.get("reason") or result.get("decision_reason") or "it was not compared"
        advice = ev.get("what_next") or result.get("what_next") or ""
        return decision, (
            f"Kept the current model: the new {title} ({yours}) is a candidate"
            + (f", {why}" if why else "")
            + (f"; {advice}" if advice else "")
            + "."
        )
    return decision, (
        f"The new {title} ({yours}) finished training but was not compared with the "
        "active one; the Models screen has it."
    )


def _latest_finished(session: Session, project_id: int) -> Job | None:
    return session.scalars(
        select(Job)
        .where(
            Job.project_id == project_id,
            Job.kind.in_(list(retraining.TRAIN_KINDS.values())),
            Job.state.in_(list(FINISHED_STATES)),
        )
        .order_by(Job.id.desc())
        .limit(1)
    ).first()


def _deciding(job: Job | None) -> bool:
    """A training that succeeded a moment ago whose promotion decision is not stored yet
    (a decision that never comes, because scoring failed, stops waiting after a while)."""
    if job is None or job.state != JobState.succeeded.value or job.finished_at is None:
        return False
    if "held_out_decision" in (job.result or {}):
        return False
    finished = job.finished_at
    if finished.tzinfo is None:
        finished = finished.replace(tzinfo=dt.UTC)
    return dt.datetime.now(dt.UTC) - finished < DECIDING


def _waiting_text(plan: Any, policy: Any) -> tuple[State, str, int | None, int | None]:
    """(state, sentence, images needed, cells needed) when no training runs."""
    if policy.mode == RetrainingMode.manual.value:
        text = "Retraining is by hand: press Retrain now to learn from your reviews."
        return "manual", text, None, None
    if policy.frozen:
        text = "Retraining is frozen in the retraining policy: nothing trains by itself."
        return "frozen", text, None, None
    ready = [k for k in plan.kinds if k.last_training_job_id is not None]
    if not ready:
        return "no_model", "No model to retrain yet: press Train to make the first one.", None, None
    if any(k.due for k in ready):
        return "due", "Enough new reviews: a retraining starts now.", 0, 0
    nearest = min(ready, key=lambda k: k.reviewed_images_needed)
    images, cells = nearest.reviewed_images_needed, nearest.cells_needed
    more = "more reviewed image starts" if images == 1 else "more reviewed images start"
    text = f"{images} {more} a retraining"
    if cells < 10 * images:
        text += f" (or {_plural(cells, 'more reviewed cell')})"
    return "waiting", text + ".", images, cells


def retrain_status(session: Session, project: Project) -> RetrainStatus:
    policy = retraining.get_policy(session, project.id)
    plan = retraining.next_training(session, project, policy)
    job = retraining.active_training(session, project.id)
    running = None
    if job is not None and job.kind in retraining.TRAIN_KINDS.values():
        corrections = corrections_of(session, job)
        running = RunningRetrain(
            job_id=job.id,
            kind=job.kind,
            title=_title(job.kind),
            state=job.state,
            progress=job.progress,
            stage=job.stage,
            eta_at=job.eta_at,
            corrections=corrections,
        )
    waiting = 0
    if job is not None:
        waiting, _, _ = retraining.counts_since(session, project.id, job.created_at)
        title = running.title if running else "Train"
        yours = (
            f"with your {_plural(running.corrections, 'correction')}"
            if running and running.corrections
            else f"(job #{job.id})"
        )
        state: State = "running"
        text = f"Retraining {title} {yours}"
        if running is None:  # Train's chain: it trains each model in turn
            text = f"Train is running (job #{job.id}); your reviews count for the next retraining"
        images = cells = None
    elif _deciding(last := _latest_finished(session, project.id)):
        # Trained; the promotion decision follows in a moment: no outcome to show yet.
        assert last is not None
        state, images, cells = "running", None, None
        text = f"Comparing the new {_title(last.kind)} with the active model on held-out images"
        last = None
    else:
        state, text, images, cells = _waiting_text(plan, policy)
    if job is not None:
        last = _latest_finished(session, project.id)
    outcome = None
    if last is not None:
        decision, sentence = outcome_text(session, last)
        outcome = RetrainOutcome(
            job_id=last.id,
            kind=last.kind,
            state=last.state,
            decision=decision,
            text=sentence,
            finished_at=last.finished_at,
        )
    return RetrainStatus(
        mode=policy.mode,
        state=state,
        text=text,
        reviewed_images_needed=images,
        cells_needed=cells,
        running=running,
        waiting_corrections=waiting,
        outcome=outcome,
    )
