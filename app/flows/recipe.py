"""One Train: the paper's recipe as one chain of the existing jobs.

SeaFeats (from its backbone's ImageNet weights by default; SimCLR pretraining first
only when SeaFeats is to start from a SimCLR encoder the project lacks), CLIP
pseudo-labels and SeaCLIP when CLIP weights are installed, then the promotion rule
after each training (``on_training_succeeded``: the first model of a kind becomes
active, later ones are scored on held-out cells), which makes the SeaFeats + SeaCLIP
ensemble serve when both are active, and finally prediction of every image with what
serves.

The plan, with the reason for each skipped step, is made before the chain starts
(``plan_recipe``) and shown by the API and the browser. The chain is one ``train`` job
whose worker runs each step as its own job row (visible in the job list, with its own
progress) in the same process; the chain's own progress is its steps' progress and its
stage names the step. Its result
holds the plan with each step's job id and state, so a chain re-delivered after its
worker was lost skips the steps that already succeeded.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel
from sqlalchemy import func, select, update
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.flows import predicting
from app.flows.training_data import JobInputError, job_params, latest_encoder
from app.images.models import Image
from app.installation import service as installation
from app.jobs import service as jobs
from app.jobs.kinds import JOB_KINDS, JobKind
from app.jobs.models import FINISHED_STATES, Job, JobState
from app.jobs.params import TrainRecipeParams
from app.jobs.runner import JobHandle, follow_up_of, run_job, runner_of
from app.jobs.service import JobCancelled
from app.labels.models import ImageLabel
from app.serving.service import ensure_version, serving
from ml.models import has_packaged_imagenet


class RecipeStep(BaseModel):
    step: str
    kind: str
    title: str
    run: bool
    # What the step gives, or why it is skipped, in a field ecologist's words.
    why: str
    # The technical detail behind that (what starts from what, how to change it), which
    # the UI keeps behind a disclosure.
    detail: str | None = None
    job_id: int | None = None
    state: str | None = None


class RecipePlan(BaseModel):
    steps: list[RecipeStep]
    # One sentence for the UI before anyone presses Train.
    summary: str
    # What is missing on this server, who can fix it (shown once) and how (for the person
    # who runs the server, behind a disclosure); None when nothing is.
    notice: str | None = None
    notice_how: str | None = None


class TrainBlocked(BaseModel):
    """Why Train cannot start yet, and what to do first."""

    reason: str
    next_step: str


def train_blocker(session: Session, project_id: int) -> TrainBlocked | None:
    """What stops Train now (every training learns from tagged images), or None."""
    tagged = session.scalar(
        select(func.count(ImageLabel.image_id))
        .join(Image, Image.id == ImageLabel.image_id)
        .where(Image.project_id == project_id)
    )
    if tagged:
        return None
    photos = session.scalar(select(func.count(Image.id)).where(Image.project_id == project_id))
    if not photos:
        return TrainBlocked(
            reason="The project has no tagged images yet: it has no photos at all.",
            next_step="Upload a survey folder with one subfolder per class on the Upload "
            "screen (each photo arrives tagged with its folder's class), then press Train.",
        )
    untagged = (
        "its one photo has no tag" if photos == 1 else f"none of its {photos} photos has a tag"
    )
    return TrainBlocked(
        reason=f"The project has no tagged images yet: {untagged}.",
        next_step="Tag photos in the gallery (select them, then press a class's number "
        "key), then press Train.",
    )


def _simclr_step(session: Session, project_id: int, params: TrainRecipeParams) -> RecipeStep:
    """SimCLR runs only when SeaFeats will start from a SimCLR encoder the project lacks:
    asked for (``init`` "simclr"), or the random-init case (a backbone without packaged
    ImageNet weights), where it pays."""
    init, backbone = params.seafeats.init, params.seafeats.backbone
    wants = init == "simclr" or (init in ("active", "auto") and not has_packaged_imagenet(backbone))
    step = RecipeStep(
        step="simclr",
        kind=JobKind.pretrain_simclr.value,
        title="SimCLR encoder",
        run=False,
        why="",
    )
    if not wants:
        starts = {
            "active": f"the active SeaFeats model, else {backbone}'s ImageNet weights",
            "auto": f"{backbone}'s ImageNet weights",
            "imagenet": f"{backbone}'s ImageNet weights",
        }
        start = starts.get(init, init)
        step.why = (
            "skipped, not needed: SeaFeats starts from a network that already learned "
            "from millions of photos, so a first pass over your photos adds nothing"
        )
        step.detail = (
            f"SeaFeats starts from {start}; SimCLR pretraining pays only for an encoder that "
            'starts from random weights. Train with seafeats init "simclr" (through the '
            "API) pretrains one first; docs/job-kinds.md lists the options."
        )
    elif latest_encoder(session, project_id, backbone) is not None:
        step.why = (
            "skipped, not needed: the project already learned what its photos look like "
            "(an earlier pretraining); SeaFeats starts from that"
        )
        step.detail = f"the project's latest SimCLR {backbone} encoder"
    else:
        step.run = True
        step.why = JOB_KINDS[JobKind.pretrain_simclr].gives
        step.detail = f"SimCLR contrastive pretraining of a {backbone} encoder, init {init}"
    return step


def plan_recipe(
    session: Session, project_id: int, settings: Settings, params: TrainRecipeParams | None = None
) -> RecipePlan:
    """What pressing Train with ``params`` will do for the project, step by step, with
    reasons."""
    clip = installation.clip_weights(settings)
    skip_clip = not clip.available
    no_clip = "skipped: this server has no CLIP weights"
    steps = [
        _simclr_step(session, project_id, params or TrainRecipeParams()),
        _step("seafeats", JobKind.train_seafeats, "SeaFeats", skip_clip),
        _step("pseudo_label", JobKind.pseudo_label, "CLIP pseudo-labels", skip_clip, no_clip),
        _step("seaclip", JobKind.train_seaclip, "SeaCLIP", skip_clip, no_clip),
        _step("predict", JobKind.predict, "Predict every image", skip_clip),
    ]
    steps[-1].detail = (
        "with what serves the project after the trainings: the SeaFeats + SeaCLIP "
        "ensemble when both are active, else the one active model"
    )
    summary = "Train runs: " + ", ".join(s.title for s in steps if s.run) + "."
    if skip_clip:
        summary += " SeaCLIP will be skipped: this server has no CLIP weights."
        return RecipePlan(
            steps=steps,
            summary=summary,
            notice=installation.CLIP_WHO,
            notice_how=clip.how_to_add,
        )
    return RecipePlan(steps=steps, summary=summary)


def _step(name: str, kind: JobKind, title: str, skip_clip: bool, skipped: str = "") -> RecipeStep:
    """A step that runs (saying what it gives, from the kind's registry entry) unless it
    needs CLIP and there is none (saying ``skipped``)."""
    runs = _runs(kind, skip_clip)
    return RecipeStep(
        step=name,
        kind=kind.value,
        title=title,
        run=runs,
        why=JOB_KINDS[kind].gives if runs else skipped,
    )


def _runs(kind: JobKind, skip_clip: bool) -> bool:
    return not skip_clip or not JOB_KINDS[kind].needs_clip


def _inputs(step: RecipeStep, params: TrainRecipeParams) -> dict[str, Any]:
    chosen: BaseModel = {
        "simclr": params.simclr,
        "pseudo_label": params.pseudo_label,
        "seafeats": params.seafeats,
        "seaclip": params.seaclip,
    }[step.step]
    return chosen.model_dump(mode="json", exclude_none=True)


def _save_plan(factory: sessionmaker[Session], job_id: int, plan: RecipePlan) -> None:
    """The chain's live plan in its result (its own session: the work session commits
    only at the end)."""
    with factory() as session:
        session.execute(
            update(Job)
            .where(Job.id == job_id, Job.state == JobState.running.value)
            .values(result={"plan": plan.model_dump(mode="json")})
        )
        session.commit()


def run_recipe(session: Session, job: Job, handle: JobHandle) -> dict[str, Any]:
    """The ``train`` job's runner: each step as its own job, run here with the chain's
    session factory and settings, and what follows each step's kind."""
    factory, settings = handle.factory, handle.settings
    params = job_params(job, TrainRecipeParams)
    earlier = RecipePlan.model_validate((job.result or {}).get("plan")) if job.result else None
    plan = earlier or plan_recipe(session, job.project_id, settings, params)
    session.commit()
    todo = [s for s in plan.steps if s.run]
    for index, step in enumerate(todo):
        stage = f"step {index + 1} of {len(todo)}: {step.title}"
        handle.report(index / len(todo), stage)
        if step.state == JobState.succeeded.value:
            continue  # done before this chain's worker was lost
        _abandon(session, step.job_id)
        share = _Share(handle, stage, index / len(todo), 1 / len(todo))
        if step.kind == JobKind.predict.value:
            step.state = _predict_all(factory, settings, session, job, step, plan, share)
        else:
            child = jobs.create_job(
                session,
                project_id=job.project_id,
                kind=step.kind,
                inputs=_inputs(step, params),
                user_id=job.created_by,
                message=f"step {index + 1} of {len(todo)} of Train (job #{job.id})",
                # A step restarted after the chain's worker was lost retries the lost
                # one, so a training goes on from its checkpoint.
                retry_of=step.job_id,
            )
            step.job_id = child.id
            step.state = JobState.running.value
            _save_plan(factory, job.id, plan)
            spec = JOB_KINDS[step.kind]
            step.state = run_job(factory, child.id, runner_of(spec), settings, share.report)
            follow = follow_up_of(spec)
            if follow is not None:
                # The chain predicts everything at its end; no separate refresh jobs.
                follow(factory, child.id, settings, refresh=False)
        _save_plan(factory, job.id, plan)
        if step.state != JobState.succeeded.value:
            child_job = session.get(Job, step.job_id, populate_existing=True)
            why = (child_job.message or child_job.error) if child_job is not None else ""
            raise JobInputError(
                f"Train stopped at step {index + 1} ({step.title}): job #{step.job_id} "
                f"{step.state}{': ' + why if why else ''}"
            )
    handle.report(1.0, "done", force=True)
    answer = serving(session, job.project_id)
    return {
        "plan": plan.model_dump(mode="json"),
        "serving": answer.describe().model_dump(mode="json"),
        "summary": f"Train finished: {answer.label()} serves the project",
    }


@dataclass
class _Share:
    """A step's part of its chain's progress: the chain's progress is its steps'
    progress, each step an equal share, written in the chain's own row (so its job, in
    the API and on the Jobs screen, says how far the whole chain is)."""

    handle: JobHandle
    stage: str
    start: float
    width: float

    def part(self, index: int, parts: int) -> _Share:
        """The ``index``-th of ``parts`` equal parts of this share."""
        width = self.width / parts
        return _Share(self.handle, self.stage, self.start + index * width, width)

    def report(self, fraction: float) -> None:
        # A cancelled chain stops before its next step; this step runs to its end.
        with contextlib.suppress(JobCancelled):
            self.handle.report(self.start + self.width * fraction, self.stage)


def _abandon(session: Session, job_id: int | None) -> None:
    """A step job left running by this chain's lost worker fails, freeing its slot."""
    if job_id is None:
        return
    child = session.get(Job, job_id, populate_existing=True)
    if child is not None and child.state not in FINISHED_STATES:
        jobs.fail_abandoned(session, child, "the Train chain's worker was lost; step restarted")


def _predict_all(
    factory: sessionmaker[Session],
    settings: Settings,
    session: Session,
    job: Job,
    step: RecipeStep,
    plan: RecipePlan,
    share: _Share,
) -> str:
    """Predict every image with the serving version and each of its members."""
    answer = ensure_version(session, serving(session, job.project_id), job.created_by)
    state = JobState.succeeded.value
    versions = answer.stored_version_ids
    for part, version_id in enumerate(versions):
        child = jobs.create_job(
            session,
            project_id=job.project_id,
            kind=JobKind.predict.value,
            inputs=predicting.predict_inputs(version_id, None),
            user_id=job.created_by,
            message=f"last step of Train (job #{job.id})",
        )
        step.job_id = child.id
        step.state = JobState.running.value
        _save_plan(factory, job.id, plan)
        predict = runner_of(JOB_KINDS[JobKind.predict])
        mine = share.part(part, len(versions))
        state = run_job(factory, child.id, predict, settings, mine.report)
        if state != JobState.succeeded.value:
            break
    return state
