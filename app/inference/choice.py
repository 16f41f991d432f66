"""Which models and which grid answer a prediction request: what serves the project
(app.serving) unless a version is named; what the caller cannot see answers 404."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from sqlalchemy.orm import Session

from app.auth import service as auth_service
from app.auth.models import User
from app.errors import ProblemError
from app.inference.body import PredictParams
from app.modelversions.calibration import temperature_of
from app.modelversions.models import ModelVersion
from app.modelversions.service import RegistryError
from app.projects.models import Project
from app.serving import service as serving_service
from app.serving.predictors import BundleRef
from ml.errors import GridError
from ml.grid import validate_grid


@dataclass
class ResolvedModels:
    project: Project
    versions: list[ModelVersion]
    # The registry version that answered (an ensemble row, or the one model).
    version: ModelVersion | None = None

    @property
    def refs(self) -> tuple[BundleRef, ...]:
        return tuple(BundleRef.of(v) for v in self.versions)

    def describe(self) -> list[dict[str, Any]]:
        return [
            {"id": v.id, "kind": v.kind, "status": v.status, "file_sha256": v.file_sha256}
            for v in self.versions
        ]


def member_project(session: Session, user: User, project_id: int) -> Project:
    project = session.get(Project, project_id)
    if project is None or auth_service.effective_role(session, user, project_id) is None:
        raise ProblemError(404, f"project {project_id} not found")
    return project


def resolve_models(
    session: Session, user: User, project_id: int | None, version_id: int | None
) -> ResolvedModels:
    """Models for a request (what serves the project unless a version is given);
    projects and versions the caller cannot see answer 404."""
    if version_id is not None:
        version = session.get(ModelVersion, version_id)
        visible = version is not None and (
            auth_service.effective_role(session, user, version.project_id) is not None
        )
        if version is None or not visible or (project_id not in (None, version.project_id)):
            raise ProblemError(404, f"model version {version_id} not found")
        project = member_project(session, user, version.project_id)
    elif project_id is None:
        raise ProblemError(422, "give project_id (its active models answer) or model_version_id")
    else:
        project = member_project(session, user, project_id)
    try:
        chosen, members = serving_service.version_for_request(session, project.id, version_id)
    except RegistryError as exc:
        raise ProblemError(exc.status, exc.detail) from None
    return ResolvedModels(project=project, versions=members, version=chosen)


def check_grid(
    rows: int | None, cols: int | None, project: Project, max_grid: int
) -> tuple[int, int]:
    rows = project.grid_rows if rows is None else rows
    cols = project.grid_cols if cols is None else cols
    try:
        validate_grid(rows, cols)
    except GridError as exc:
        raise ProblemError(422, str(exc)) from None
    if rows > max_grid or cols > max_grid:
        raise ProblemError(
            422, f"grid of {rows} x {cols} exceeds the maximum of {max_grid} per side"
        )
    return rows, cols


@dataclass
class Choice:
    """Everything a prediction needs from the database, read before the models run."""

    project_id: int
    refs: tuple[BundleRef, ...]
    rows: int
    cols: int
    described: list[dict[str, Any]]
    # The answering version's fitted temperature (1: its confidence is not checked yet).
    temperature: float = 1.0

    @property
    def version_ids(self) -> str:
        return ",".join(str(v["id"]) for v in self.described)


def choose(session: Session, user: User, params: PredictParams, max_grid: int) -> Choice:
    models = resolve_models(session, user, params.project_id, params.model_version_id)
    rows, cols = check_grid(params.rows, params.cols, models.project, max_grid)
    return Choice(
        models.project.id,
        models.refs,
        rows,
        cols,
        models.describe(),
        temperature_of(models.version),
    )
