"""FastAPI dependencies: who is calling, and may they touch this project.

Cookie-authenticated requests with unsafe methods must carry ``X-CSRF-Token`` equal to
the ``seagrass_csrf`` cookie (double submit, HMAC-bound to the session); requests with
``Authorization: Bearer <token>`` are not exposed to CSRF and skip the check.
Projects the caller is not a member of answer 404, as if they did not exist.
"""

from __future__ import annotations

import hmac
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from sqlalchemy.orm import Session

from app.auth import service
from app.auth.models import Role, User
from app.config import Settings
from app.deps import DbId, SessionDep, SettingsDep
from app.projects.models import Project

SESSION_COOKIE = "seagrass_session"
CSRF_COOKIE = "seagrass_csrf"
CSRF_HEADER = "X-CSRF-Token"
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS", "TRACE"})


def _unauthorised(detail: str) -> HTTPException:
    return HTTPException(401, detail, headers={"WWW-Authenticate": "Bearer"})


def optional_user(request: Request, session: SessionDep, settings: SettingsDep) -> User | None:
    authorization = request.headers.get("authorization")
    if authorization:
        scheme, _, credentials = authorization.partition(" ")
        if scheme.lower() != "bearer" or not credentials.strip():
            raise _unauthorised("Authorization header must be 'Bearer <token>'")
        user = service.user_for_api_token(session, credentials.strip())
        if user is None:
            raise _unauthorised("invalid or revoked API token")
        session.commit()
        return user
    cookie = request.cookies.get(SESSION_COOKIE)
    if not cookie:
        return None
    user = service.user_for_browser_session(session, cookie)
    if user is None:
        raise _unauthorised("session expired or logged out; log in again")
    if request.method not in SAFE_METHODS:
        check_csrf(request, settings, cookie)
    return user


def check_csrf(request: Request, settings: Settings, session_cookie: str) -> None:
    """403 unless the X-CSRF-Token header and the csrf cookie both carry this session's
    token (compared as bytes: header text may hold any byte)."""
    expected = service.csrf_token_for(settings.secret_key, session_cookie).encode()
    header = request.headers.get(CSRF_HEADER, "").encode("utf-8", "replace")
    csrf_cookie = request.cookies.get(CSRF_COOKIE, "").encode("utf-8", "replace")
    if not (hmac.compare_digest(header, expected) and hmac.compare_digest(csrf_cookie, expected)):
        raise HTTPException(403, f"missing or wrong {CSRF_HEADER} header (CSRF protection)")


def _logged_in(user: User | None) -> User:
    if user is None:
        raise _unauthorised("not logged in: send 'Authorization: Bearer <token>' or log in")
    return user


async def current_user(user: User | None = Depends(optional_user)) -> User:
    return _logged_in(user)


CurrentUser = Annotated[User, Depends(current_user)]


async def site_admin(user: CurrentUser) -> User:
    if not user.is_admin:
        raise HTTPException(403, "only site administrators may do this")
    return user


SiteAdmin = Annotated[User, Depends(site_admin)]


@dataclass
class ProjectAccess:
    project: Project
    user: User
    role: Role


def check_project(session: Session, user: User, project_id: int, minimum: Role) -> ProjectAccess:
    """The project if ``user`` has at least ``minimum`` there; 404 when not a member."""
    project = session.get(Project, project_id)
    role = service.effective_role(session, user, project_id) if project is not None else None
    if project is None or role is None:
        raise HTTPException(404, f"project {project_id} not found")
    if role.rank < minimum.rank:
        raise HTTPException(
            403, f"this needs the {minimum.value} role in the project; you are {role.value}"
        )
    return ProjectAccess(project=project, user=user, role=role)


def require_role(minimum: Role) -> Callable[..., ProjectAccess]:
    """Dependency for routes with a ``project_id`` path parameter. It authenticates the
    caller itself rather than through CurrentUser: FastAPI runs each sync dependency
    in its thread pool, and on a busy server every hop waits for a thread and the GIL."""

    def dependency(
        project_id: DbId, request: Request, session: SessionDep, settings: SettingsDep
    ) -> ProjectAccess:
        user = _logged_in(optional_user(request, session, settings))
        return check_project(session, user, project_id, minimum)

    return dependency


viewer = require_role(Role.viewer)
annotator = require_role(Role.annotator)
project_admin = require_role(Role.admin)

# The caller's access to the route's project, at least at that role.
ViewerAccess = Annotated[ProjectAccess, Depends(viewer)]
AnnotatorAccess = Annotated[ProjectAccess, Depends(annotator)]
AdminAccess = Annotated[ProjectAccess, Depends(project_admin)]
