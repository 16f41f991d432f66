"""Checks of a job's inputs against the project, done at submission so a bad request
answers at once instead of failing later in a worker: what the parameters refer to
(images, model versions, a pseudo-label job) must be the project's own (404 otherwise,
as for an id in a path), and the project must be able to run the kind (422).

The Train chain's inputs hold each step's parameters; every step is checked the same
way, through the registry's schema of the kind it runs."""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.exports.registry import EXPORTS
from app.images.models import Image
from app.jobs.kinds import JOB_KINDS, JobKind
from app.jobs.models import Job
from app.jobs.params import JobParams
from app.jobs.service import JobError
from app.modelversions.models import ModelVersion
from app.projects.models import Project
from app.serving.service import serving

# Ids per IN (...) query: PostgreSQL takes at most 65 535 parameters in one statement.
IDS_PER_QUERY = 10_000


class InputError(JobError):
    status = 422


class ReferenceNotFound(JobError):
    """A parameter names something that is not the project's (or does not exist)."""

    status = 404


def check_inputs(
    session: Session, project: Project, kind: str, params: dict[str, Any]
) -> dict[str, Any]:
    spec = JOB_KINDS[kind]
    _check_references(session, project, spec.params, params, "params")
    if kind == JobKind.export and params.get("format") not in EXPORTS:
        raise InputError(f"params.format: expected one of {', '.join(EXPORTS)}")
    predict_default = kind == JobKind.predict and params.get("model_version_id") is None
    if predict_default and not serving(session, project.id).answers:
        raise InputError(
            "the project has no active model to predict with: promote a model version "
            "or pass params.model_version_id"
        )
    return params


def _check_references(
    session: Session,
    project: Project,
    model: type[JobParams],
    params: dict[str, Any],
    where: str,
) -> None:
    """Check (and normalise) the references in ``params`` of ``model``, and in each
    nested step's parameters."""
    image_ids = params.get("image_ids")
    if image_ids is not None:
        unique = sorted(set(image_ids))
        found = sum(
            int(
                session.scalar(
                    select(func.count(Image.id)).where(
                        Image.project_id == project.id,
                        Image.id.in_(unique[start : start + IDS_PER_QUERY]),
                    )
                )
                or 0
            )
            for start in range(0, len(unique), IDS_PER_QUERY)
        )
        if found != len(unique):
            raise ReferenceNotFound(
                f"{where}.image_ids: {len(unique) - found} of the ids are not images "
                "of this project"
            )
        params["image_ids"] = unique
    version_id = params.get("model_version_id")
    if version_id is not None:
        version = session.get(ModelVersion, version_id)
        if version is None or version.project_id != project.id:
            raise ReferenceNotFound(
                f"{where}.model_version_id: model version {version_id} not found in this project"
            )
    init = params.get("init")
    if isinstance(init, str) and init.startswith("model:"):
        wanted = next((s.trains for s in JOB_KINDS.values() if s.params is model), None)
        parent = session.get(ModelVersion, int(init.split(":", 1)[1]))
        if parent is None or parent.project_id != project.id or parent.kind != wanted:
            raise ReferenceNotFound(
                f"{where}.init: no {wanted} model version {init[6:]} in this project"
            )
    pseudo_id = params.get("pseudo_label_job_id")
    if pseudo_id is not None:
        pseudo = session.get(Job, pseudo_id)
        if pseudo is None or pseudo.project_id != project.id or pseudo.kind != JobKind.pseudo_label:
            raise ReferenceNotFound(
                f"{where}.pseudo_label_job_id: no pseudo-label job {pseudo_id} in this project"
            )
    for name, info in model.model_fields.items():
        step, values = info.annotation, params.get(name)
        if isinstance(step, type) and issubclass(step, JobParams) and isinstance(values, dict):
            _check_references(session, project, step, values, f"{where}.{name}")
