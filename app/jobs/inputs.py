"""Checks of a job's inputs against the project, done at submission so a bad request
answers 4xx at once instead of failing later in a worker."""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.exports.formats import EXPORTS
from app.images.models import Image
from app.jobs.models import JobKind
from app.jobs.service import JobError
from app.modelversions.models import ModelVersion
from app.projects.models import Project
from app.serving.service import serving


class InputError(JobError):
    status = 422


def check_inputs(
    session: Session, project: Project, kind: str, params: dict[str, Any]
) -> dict[str, Any]:
    image_ids = params.get("image_ids")
    if image_ids is not None:
        unique = sorted(set(image_ids))
        found = session.scalar(
            select(func.count(Image.id)).where(Image.project_id == project.id, Image.id.in_(unique))
        )
        if found != len(unique):
            raise InputError(
                f"params.image_ids: {len(unique) - int(found or 0)} of the ids are not images "
                "of this project"
            )
        params["image_ids"] = unique
    version_id = params.get("model_version_id")
    if version_id is not None:
        version = session.get(ModelVersion, version_id)
        if version is None or version.project_id != project.id:
            raise InputError(
                f"params.model_version_id: model version {version_id} not found in this project"
            )
    init = params.get("init")
    if isinstance(init, str) and init.startswith("model:"):
        parent = session.get(ModelVersion, int(init.split(":", 1)[1]))
        wanted = "seafeats" if kind == JobKind.train_seafeats.value else "seaclip"
        if parent is None or parent.project_id != project.id or parent.kind != wanted:
            raise InputError(f"params.init: no {wanted} model version {init[6:]} in this project")
    if kind == JobKind.export.value and params.get("format") not in EXPORTS:
        raise InputError(f"params.format: expected one of {', '.join(EXPORTS)}")
    predict_default = kind == JobKind.predict.value and version_id is None
    if predict_default and not serving(session, project.id).answers:
        raise InputError(
            "the project has no active model to predict with: promote a model version "
            "or pass params.model_version_id"
        )
    return params
