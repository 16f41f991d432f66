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
progress) in the same process; the chain's own progress names the step. Its result
holds the plan with each step's job id and state, so a chain re-delivered after its
worker was lost skips the steps that already succeeded.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel
from sqlalchemy import update
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.flows import predicting
from app.flows.training_data import JobInputError, job_params, latest_encoder
from app.installation import service as installation
from app.jobs import service as jobs
from app.jobs.kinds import JOB_KINDS, JobKind
from app.jobs.models import FINISHED_STATES, Job, JobState
from app.jobs.params import TrainRecipeParams
from app.jobs.runner import JobHandle, follow_up_of, run_job, runner_of
from app.serving.service import ensure_version, serving
from ml.models import has_packaged_imagenet


class RecipeStep(BaseModel):
    step: str
    kind: str
    title: str
    run: bool
    # Why the step is skipped (plain words), or what it does.
    why: str
    how_to_enable: str | None = None
    job_id: int | None = None
    state: str | None = None


class RecipePlan(BaseModel):
    steps: list[RecipeStep]
    # One sentence for the UI before anyone presses Train.
    summary: str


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
        step.why = f"skipped: SeaFeats starts from {start}; SimCLR pays for a random init"
        step.how_to_enable = 'Train with seafeats init "simclr" pretrains one first'
    elif latest_encoder(session, project_id, backbone) is not None:
        step.why = f"the project already has a SimCLR {backbone} encoder; SeaFeats starts from it"
    else:
        step.run = True
        step.why = (
            "learns what the project's photos look like, without labels, as SeaFeats' "
            "starting point"
        )
    return step


def plan_recipe(
    session: Session, project_id: int, settings: Settings, params: TrainRecipeParams | None = None
) -> RecipePlan:
    """What pressing Train with ``params`` will do for the project, step by step, with
    reasons."""
    clip = installation.clip_weights(settings)
    steps = [
        _simclr_step(session, project_id, params or TrainRecipeParams()),
        RecipeStep(
            step="seafeats",
            kind=JobKind.train_seafeats.value,
            title="SeaFeats",
            run=True,
            why="learns the patch grid from the image tags",
        ),
    ]
    skip_clip = None if clip.available else (clip.reason or "no CLIP weights are installed")
    steps.append(
        RecipeStep(
            step="pseudo_label",
            kind=JobKind.pseudo_label.value,
            title="CLIP pseudo-labels",
            run=_runs(JobKind.pseudo_label, skip_clip),
            why="skipped: they need CLIP weights, like SeaCLIP (below)"
            if skip_clip
            else "CLIP labels each cell: SeaCLIP's training labels",
        )
    )
    steps.append(
        RecipeStep(
            step="seaclip",
            kind=JobKind.train_seaclip.value,
            title="SeaCLIP",
            run=_runs(JobKind.train_seaclip, skip_clip),
            why=f"skipped: {skip_clip}" if skip_clip else "learns from CLIP's labels",
            how_to_enable=clip.how_to_add if skip_clip else None,
        )
    )
    steps.append(
        RecipeStep(
            step="predict",
            kind=JobKind.predict.value,
            title="Predict every image",
            run=True,
            why="with what serves the project after the trainings: the SeaFeats + SeaCLIP "
            "ensemble when both are active, else the one active model",
        )
    )
    summary = "Train runs: " + ", ".join(s.title for s in steps if s.run) + "."
    if skip_clip:
        summary += f" SeaCLIP will be skipped. {skip_clip} {clip.how_to_add or ''}".rstrip()
    return RecipePlan(steps=steps, summary=summary)


def _runs(kind: JobKind, skip_clip: str | None) -> bool:
    return skip_clip is None or not JOB_KINDS[kind].needs_clip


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
        handle.report(index / len(todo), f"step {index + 1} of {len(todo)}: {step.title}")
        if step.state == JobState.succeeded.value:
            continue  # done before this chain's worker was lost
        _abandon(session, step.job_id)
        if step.kind == JobKind.predict.value:
            step.state = _predict_all(factory, settings, session, job, step, plan)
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
            _save_plan(factory, job.id, plan)
            spec = JOB_KINDS[step.kind]
            step.state = run_job(factory, child.id, runner_of(spec), settings)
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
) -> str:
    """Predict every image with the serving version and each of its members."""
    answer = ensure_version(session, serving(session, job.project_id), job.created_by)
    state = JobState.succeeded.value
    for version_id in answer.stored_version_ids:
        child = jobs.create_job(
            session,
            project_id=job.project_id,
            kind=JobKind.predict.value,
            inputs=predicting.predict_inputs(version_id, None),
            user_id=job.created_by,
            message=f"last step of Train (job #{job.id})",
        )
        step.job_id = child.id
        _save_plan(factory, job.id, plan)
        state = run_job(factory, child.id, runner_of(JOB_KINDS[JobKind.predict]), settings)
        if state != JobState.succeeded.value:
            break
    return state
