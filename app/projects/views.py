"""Project endpoints: create, list mine, get, edit, delete, members."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Response

from app.auth.deps import AdminAccess, CurrentUser, ViewerAccess
from app.auth.models import Role
from app.auth.schemas import LoginLinkRead
from app.auth.service import may_create_projects, may_invite_new_people
from app.deps import DbId, SessionDep, SettingsDep, StorageDep
from app.errors import problem_responses
from app.flows.invites import add_person, invite_member
from app.images.service import delete_unreferenced_files, project_image_keys
from app.projects import service
from app.projects.schemas import (
    InviteRead,
    MemberAdd,
    MemberRead,
    MemberUpdate,
    ProjectCreate,
    ProjectRead,
    ProjectUpdate,
    project_read,
)
from app.serving.service import serving

router = APIRouter(tags=["projects"], responses=problem_responses(401, 403, 404, 422))


CREATE_REFUSED = (
    "only site administrators and the people they allow may create projects here; ask a "
    "site administrator to allow you (Your account, Users, Allow projects) or to make "
    "the project and add you to it"
)
INVITE_REFUSED = (
    "only site administrators may invite people here (an invitation gives a sign-in "
    "link); use Add member instead and ask a site administrator to send the person a "
    "sign-in link, or to let project admins invite (SEAGRASS_PROJECT_ADMINS_MAY_INVITE)"
)


@router.post("/projects", status_code=201)
def create_project(
    body: ProjectCreate, user: CurrentUser, session: SessionDep, settings: SettingsDep
) -> ProjectRead:
    """Create a project, with the caller as its admin. Who may is
    Settings.project_creators (by default site admins and the users they allow)."""
    if not may_create_projects(user, settings.project_creators):
        raise HTTPException(403, CREATE_REFUSED)
    project = service.create_project(session, body, user)
    session.commit()
    return project_read(project, Role.admin)


@router.get("/projects")
def list_projects(user: CurrentUser, session: SessionDep) -> list[ProjectRead]:
    return [project_read(p, role) for p, role in service.list_projects(session, user)]


@router.get("/projects/{project_id}")
def get_project(access: ViewerAccess, session: SessionDep) -> ProjectRead:
    answer = serving(session, access.project.id)
    return project_read(access.project, access.role, answer.describe())


@router.patch("/projects/{project_id}", responses=problem_responses(409))
def update_project(body: ProjectUpdate, access: AdminAccess, session: SessionDep) -> ProjectRead:
    project = service.update_project(session, access.project, body)
    session.commit()
    return project_read(project, access.role)


@router.delete("/projects/{project_id}", status_code=204, response_class=Response)
def delete_project(access: AdminAccess, session: SessionDep, storage: StorageDep) -> Response:
    keys = project_image_keys(session, access.project)
    session.delete(access.project)
    session.commit()
    delete_unreferenced_files(session, storage, keys)
    return Response(status_code=204)


@router.get("/projects/{project_id}/members")
def list_members(access: ViewerAccess, session: SessionDep) -> list[MemberRead]:
    return service.list_members(session, access.project.id)


@router.post("/projects/{project_id}/members", status_code=201, responses=problem_responses(409))
def add_member(
    body: MemberAdd, access: AdminAccess, session: SessionDep, settings: SettingsDep
) -> list[MemberRead]:
    """Add a person by e-mail (ids are not accepted: a project admin must not be able
    to list accounts by trying them). The answer is the same whether or not they have
    an account: one with no password is made if needed, which a site admin's sign-in
    link (or an invite) lets them into."""
    add_person(
        session, access.project, body.email, body.role, max_members=settings.project_members_max
    )
    session.commit()
    return service.list_members(session, access.project.id)


@router.post("/projects/{project_id}/invites", status_code=201, responses=problem_responses(409))
def invite(
    body: MemberAdd,
    access: AdminAccess,
    session: SessionDep,
    settings: SettingsDep,
) -> InviteRead:
    """Add a person by e-mail and return a one-time link to pass on (shown once): it
    signs a new person in to set their password, and tells someone who already has an
    account to sign in as usual. Site admins may invite; project admins only where
    Settings.project_admins_may_invite allows."""
    if not may_invite_new_people(access.user, settings.project_admins_may_invite):
        raise HTTPException(403, INVITE_REFUSED)
    link = invite_member(
        session,
        access.project,
        body.email,
        body.role,
        link_minutes=settings.login_link_minutes,
        base_url=settings.base_url(),
        max_members=settings.project_members_max,
    )
    session.commit()
    return InviteRead(
        members=service.list_members(session, access.project.id),
        login_link=LoginLinkRead(
            url=link.url, expires_at=link.expires_at, warning=settings.local_links_warning()
        ),
    )


@router.patch("/projects/{project_id}/members/{user_id}", responses=problem_responses(409))
def change_member_role(
    user_id: DbId,
    body: MemberUpdate,
    access: AdminAccess,
    session: SessionDep,
) -> list[MemberRead]:
    service.change_role(session, service.get_member(session, access.project.id, user_id), body.role)
    session.commit()
    return service.list_members(session, access.project.id)


@router.delete(
    "/projects/{project_id}/members/{user_id}",
    status_code=204,
    response_class=Response,
    responses=problem_responses(409),
)
def remove_member(user_id: DbId, access: AdminAccess, session: SessionDep) -> Response:
    service.remove_member(session, service.get_member(session, access.project.id, user_id))
    session.commit()
    return Response(status_code=204)
