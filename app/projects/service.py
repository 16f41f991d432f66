"""Project and membership services."""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app.auth.models import Membership, Role, User
from app.db import utcnow
from app.errors import ProblemError
from app.images import mappable
from app.images.models import Image
from app.labels.models import UNCLASSIFIED, UNCLASSIFIED_NAME, ImageLabel, PatchLabel
from app.projects.models import Project
from app.projects.schemas import MemberRead, ProjectCreate, ProjectUpdate
from ml.classes import ALL_SEAGRASS
from ml.cover_stats import DEFAULT_COVER_CLASSES


def create_project(session: Session, body: ProjectCreate, user: User) -> Project:
    project = Project(
        name=body.name.strip(),
        description=body.description,
        classes=[c.model_dump() for c in body.classes],
        grid_rows=body.grid_rows,
        grid_cols=body.grid_cols,
        prompts=body.prompts,
        unclassified_cells=body.unclassified_cells,
        created_by=user.id,
    )
    _check_unclassified_name(project)
    session.add(project)
    session.flush()
    session.add(Membership(project_id=project.id, user_id=user.id, role=Role.admin.value))
    session.flush()
    return project


def list_projects(session: Session, user: User) -> list[tuple[Project, Role]]:
    if user.is_admin:
        return [(p, Role.admin) for p in session.scalars(select(Project).order_by(Project.id))]
    rows = session.execute(
        select(Project, Membership.role)
        .join(Membership, Membership.project_id == Project.id)
        .where(Membership.user_id == user.id)
        .order_by(Project.id)
    )
    return [(p, Role(role)) for p, role in rows]


def _max_label_in_use(session: Session, project_id: int) -> int | None:
    image_max = session.scalar(
        select(func.max(ImageLabel.label))
        .join(Image, Image.id == ImageLabel.image_id)
        .where(Image.project_id == project_id)
    )
    patch_max = session.scalar(
        select(func.max(PatchLabel.label))
        .join(Image, Image.id == PatchLabel.image_id)
        .where(Image.project_id == project_id)
    )
    values = [v for v in (image_max, patch_max) if v is not None]
    return max(values) if values else None


MAX_GROUPS = 20


def _check_class_groups(project: Project) -> None:
    """Every group member is a class; no group is named like a class."""
    names = set(project.class_names)
    groups = project.class_groups or {}
    if len(groups) > MAX_GROUPS:
        raise ProblemError(422, f"class_groups: at most {MAX_GROUPS} groups")
    for group, members in groups.items():
        if group in names or group == ALL_SEAGRASS:
            raise ProblemError(422, f"class_groups: group {group!r} has the name of a class")
        unknown = [m for m in members if m not in names]
        if unknown:
            raise ProblemError(
                422,
                f"class_groups: {group!r} names {', '.join(map(repr, unknown))}, not classes "
                "of this project; take them out of the group (Sites & surveys, Cover "
                "settings) or send class_groups with this change",
            )


def _groups_renamed(
    groups: dict[str, list[str]] | None, renamed: dict[str, str]
) -> dict[str, list[str]] | None:
    """The class groups after classes were renamed in place (class i keeps its place):
    a group follows its members' new names. A removed class stays named, so the check
    below says which group still holds it."""
    if not groups:
        return groups
    return {name: [renamed.get(m, m) for m in members] for name, members in groups.items()}


def _check_unclassified_name(project: Project) -> None:
    """A class named "Unclassified" and the Unclassified cell label cannot both exist."""
    if project.unclassified_cells and UNCLASSIFIED_NAME.casefold() in (
        n.casefold() for n in project.class_names
    ):
        raise ProblemError(
            422,
            f"a class is named {UNCLASSIFIED_NAME!r}, the name of the Unclassified cell "
            "label; rename the class or leave unclassified_cells off",
        )


def update_project(session: Session, project: Project, body: ProjectUpdate) -> Project:
    if body.classes is not None:
        in_use = _max_label_in_use(session, project.id)
        if in_use is not None and in_use >= len(body.classes):
            raise ProblemError(
                409,
                f"class {in_use} ({project.class_names[in_use]!r}) is still used by labels; "
                f"a list of {len(body.classes)} classes would orphan them. Relabel or delete "
                "those labels first, or rename classes instead of removing them",
            )
        renamed = dict(zip(project.class_names, (c.name for c in body.classes), strict=False))
        project.classes = [c.model_dump() for c in body.classes]
        if "class_groups" not in body.model_fields_set:
            project.class_groups = _groups_renamed(project.class_groups, renamed)
    rows = body.grid_rows if body.grid_rows is not None else project.grid_rows
    cols = body.grid_cols if body.grid_cols is not None else project.grid_cols
    if (rows, cols) != (project.grid_rows, project.grid_cols):
        has_cells = session.scalar(
            select(PatchLabel.id)
            .join(Image, Image.id == PatchLabel.image_id)
            .where(Image.project_id == project.id)
            .limit(1)
        )
        if has_cells is not None:
            raise ProblemError(
                409,
                f"the project has patch labels on its {project.grid_rows}x{project.grid_cols} "
                "grid; changing the grid would orphan them",
            )
        project.grid_rows, project.grid_cols = rows, cols
        mappable.regrid(session, project.id, rows, cols)
    if body.name is not None:
        project.name = body.name.strip()
    if body.description is not None:
        project.description = body.description
    if body.prompts is not None:
        project.prompts = body.prompts
    if body.unclassified_cells is False and project.unclassified_cells:
        in_use = session.scalar(
            select(PatchLabel.id)
            .join(Image, Image.id == PatchLabel.image_id)
            .where(Image.project_id == project.id, PatchLabel.label == UNCLASSIFIED)
            .limit(1)
        )
        if in_use is not None:
            raise ProblemError(
                409,
                "cells are still marked Unclassified; review them as a class or clear them "
                "before turning the Unclassified label off",
            )
    if body.unclassified_cells is not None:
        project.unclassified_cells = body.unclassified_cells
    if body.cover_classes is not None:
        project.cover_classes = body.cover_classes
    if "cover_class_bounds" in body.model_fields_set:
        bounds = body.cover_class_bounds
        # The default scale is stored as null, as every project had it.
        default = bounds is None or tuple(bounds) == DEFAULT_COVER_CLASSES
        project.cover_class_bounds = None if default else bounds
    if "class_groups" in body.model_fields_set:
        project.class_groups = body.class_groups or None
    _check_class_groups(project)
    _check_unclassified_name(project)
    project.updated_at = utcnow()
    session.flush()
    return project


def list_members(session: Session, project_id: int) -> list[MemberRead]:
    rows = session.execute(
        select(Membership, User)
        .join(User, User.id == Membership.user_id)
        .where(Membership.project_id == project_id)
        .order_by(Membership.id)
    )
    return [
        MemberRead(
            user_id=u.id,
            email=u.email,
            display_name=u.display_name,
            role=Role(m.role),
            created_at=m.created_at,
        )
        for m, u in rows
    ]


def _admins(session: Session, project_id: int) -> int:
    return int(
        session.scalar(
            select(func.count())
            .select_from(Membership)
            .where(Membership.project_id == project_id, Membership.role == Role.admin.value)
        )
        or 0
    )


def add_member(
    session: Session, project: Project, user: User, role: Role, *, max_members: int
) -> Membership:
    existing = session.scalar(
        select(Membership).where(Membership.project_id == project.id, Membership.user_id == user.id)
    )
    if existing is not None:
        raise ProblemError(
            409,
            f"{user.email} is already a member of this project, as {existing.role}; "
            "nothing was sent. To give them another role, change their role in the "
            "member list",
        )
    members = session.scalar(
        select(func.count()).select_from(Membership).where(Membership.project_id == project.id)
    )
    if (members or 0) >= max_members:
        raise ProblemError(
            409,
            f"the project has {max_members} members, the most one project may have; "
            "remove someone who no longer works on it first",
        )
    member = Membership(project_id=project.id, user_id=user.id, role=role.value)
    session.add(member)
    session.flush()
    return member


def get_member(session: Session, project_id: int, user_id: int) -> Membership:
    member = session.scalar(
        select(Membership).where(Membership.project_id == project_id, Membership.user_id == user_id)
    )
    if member is None:
        raise ProblemError(404, f"user {user_id} is not a member of this project")
    return member


def change_role(session: Session, member: Membership, role: Role) -> Membership:
    if (
        member.role == Role.admin.value
        and role != Role.admin
        and _admins(session, member.project_id) <= 1
    ):
        raise ProblemError(409, "a project needs at least one admin; promote someone else first")
    member.role = role.value
    session.flush()
    return member


def remove_member(session: Session, member: Membership) -> None:
    if member.role == Role.admin.value and _admins(session, member.project_id) <= 1:
        raise ProblemError(409, "cannot remove the project's last admin")
    session.delete(member)
    session.flush()
