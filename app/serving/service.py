"""Which model versions answer for a project: the one rule every consumer asks.

In order: the promoted (active) ensemble version; else the active SeaFeats and SeaCLIP
versions together (as the ensemble version over exactly those two, when one is
registered); else the one active model. The upload hook, predict jobs, batch and
synchronous prediction, the review queue, cover, exports and the browser all read this,
so they never disagree about what a project's map is made of.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.modelversions import service as registry
from app.modelversions.models import ModelKind, ModelStatus, ModelVersion
from app.serving.schemas import ServingRead
from ml.kinds import ENSEMBLE_MEMBERS, MODEL_KINDS_REGISTRY

# The kinds that make up the default ensemble, in the order their members are listed.
ENSEMBLE_KINDS = ENSEMBLE_MEMBERS


class ServingError(registry.RegistryError):
    """A version that cannot answer (a deleted member, a member without a file)."""


@dataclass(frozen=True)
class Serving:
    """What answers for a project.

    ``version`` is the registry version whose stored predictions are the project's map
    (the ensemble row, or the one model); it is None only when the active SeaFeats and
    SeaCLIP pair has no ensemble row yet (``ensure_version`` registers one).
    ``members`` are the models that run, one per kind."""

    project_id: int
    version: ModelVersion | None
    members: tuple[ModelVersion, ...]
    since: dt.datetime | None
    rule: str

    @property
    def answers(self) -> bool:
        return bool(self.members)

    @property
    def member_ids(self) -> list[int]:
        return [m.id for m in self.members]

    @property
    def kinds(self) -> list[str]:
        return [m.kind for m in self.members]

    @property
    def stored_version_ids(self) -> list[int]:
        """Versions whose predictions are kept: the answer and, for an ensemble, each
        member (the review queue compares the members cell by cell)."""
        ids = [self.version.id] if self.version is not None else []
        return ids + [i for i in self.member_ids if i not in ids]

    def describe(self) -> ServingRead:
        return ServingRead(
            version_id=self.version.id if self.version is not None else None,
            kind=self.version.kind if self.version is not None else None,
            member_ids=self.member_ids,
            kinds=self.kinds,
            since=self.since,
            rule=self.rule,
            label=self.label(),
        )

    def label(self) -> str:
        """How screens name what they show, e.g. ``Ensemble #7 (SeaFeats #3 + SeaCLIP #5)``."""
        if not self.members:
            return "no model yet"
        parts = " + ".join(f"{KIND_NAMES.get(m.kind, m.kind)} #{m.id}" for m in self.members)
        if self.version is None or self.version.kind != ModelKind.ensemble.value:
            return parts
        return f"Ensemble #{self.version.id} ({parts})"


KIND_NAMES = {name: spec.title for name, spec in MODEL_KINDS_REGISTRY.items()}


def members_of(session: Session, version: ModelVersion) -> list[ModelVersion]:
    """The models a version runs: itself, or an ensemble's members (expanded here only)."""
    if version.kind != ModelKind.ensemble.value:
        return [version]
    found = [session.get(ModelVersion, i) for i in version.components or []]
    if not found or any(m is None for m in found):
        raise ServingError(f"ensemble version {version.id} has a deleted member")
    return [m for m in found if m is not None]


def runnable_members(session: Session, version: ModelVersion) -> list[ModelVersion]:
    """``members_of`` a version that is about to run: each must have its model file."""
    members = members_of(session, version)
    for member in members:
        if not member.file_key:
            raise ServingError(f"model version {member.id} has no model file")
    return members


def _active(session: Session, project_id: int) -> list[ModelVersion]:
    return list(
        session.scalars(
            select(ModelVersion)
            .where(
                ModelVersion.project_id == project_id,
                ModelVersion.status == ModelStatus.active.value,
            )
            .order_by(ModelVersion.promoted_at.desc(), ModelVersion.id.desc())
        )
    )


def ensemble_over(
    session: Session, project_id: int, member_ids: Sequence[int]
) -> ModelVersion | None:
    """The registered ensemble version with exactly these members, if any (the first
    one, so registering another over the same members does not change what serves)."""
    wanted = list(member_ids)
    for version in session.scalars(
        select(ModelVersion)
        .where(ModelVersion.project_id == project_id, ModelVersion.kind == ModelKind.ensemble.value)
        .order_by(ModelVersion.id)
    ):
        if list(version.components or []) == wanted:
            return version
    return None


def serving(session: Session, project_id: int) -> Serving:
    """The versions that answer for the project now (see the module docstring)."""
    active = _active(session, project_id)
    for version in active:
        if version.kind == ModelKind.ensemble.value:
            return Serving(
                project_id,
                version,
                tuple(members_of(session, version)),
                version.promoted_at,
                "the promoted ensemble",
            )
    by_kind: dict[str, ModelVersion] = {}
    for version in active:
        by_kind.setdefault(version.kind, version)
    members = [by_kind[k] for k in ENSEMBLE_KINDS if k in by_kind]
    if not members:
        return Serving(project_id, None, (), None, "no active model")
    since = max((m.promoted_at for m in members if m.promoted_at is not None), default=None)
    if len(members) == 1:
        return Serving(project_id, members[0], (members[0],), since, "the one active model")
    pair = ensemble_over(session, project_id, [m.id for m in members])
    return Serving(
        project_id, pair, tuple(members), since, "the active SeaFeats and SeaCLIP together"
    )


def ensure_version(session: Session, answer: Serving, user_id: int | None) -> Serving:
    """``answer`` with its stored version registered: the ensemble row over the active
    SeaFeats and SeaCLIP pair is added (as a candidate) when it does not exist yet."""
    if answer.version is not None or not answer.members:
        return answer
    ensemble = registry.create_ensemble(session, answer.project_id, answer.member_ids, user_id)
    ensemble.note = "the active SeaFeats and SeaCLIP models together (the serving rule)"
    session.commit()
    return Serving(answer.project_id, ensemble, answer.members, answer.since, answer.rule)


def version_for_request(
    session: Session, project_id: int, version_id: int | None
) -> tuple[ModelVersion | None, list[ModelVersion]]:
    """(version, members) for a prediction request: the given version of the project, or
    what serves the project when none is given. Raises ``RegistryError`` (404/422)."""
    if version_id is not None:
        version = registry.get_version(session, project_id, version_id)
        return version, runnable_members(session, version)
    answer = serving(session, project_id)
    if not answer.answers:
        raise registry.RegistryError(
            f"project {project_id} has no active model: train one (press Train) or promote "
            "a model version",
            status=422,
        )
    if answer.version is not None:
        return answer.version, runnable_members(session, answer.version)
    return None, [runnable_members(session, m)[0] for m in answer.members]
