"""Invite a person into a project: a new account, its membership and a one-time link."""

from __future__ import annotations

from sqlalchemy.orm import Session

from app.auth import service as auth_service
from app.auth.models import Role
from app.errors import ProblemError
from app.projects import service as projects_service
from app.projects.models import Project


def invite_member(
    session: Session,
    project: Project,
    email: str,
    role: Role,
    *,
    link_minutes: int,
    base_url: str,
) -> auth_service.IssuedLink:
    """Create an account for ``email`` (no password yet) as a member of ``project``
    and return the one-time sign-in link to pass on; with it the person sets their
    password. An existing account is refused (add it as a member instead). The
    caller commits."""
    if auth_service.get_user_by_email(session, email) is not None:
        raise ProblemError(409, f"{email.strip()} already has an account: add them as a member")
    try:
        user = auth_service.create_user(session, email)
    except auth_service.AuthError as exc:
        raise ProblemError(422, str(exc)) from None
    projects_service.add_member(session, project, user, role)
    return auth_service.issue_login_link(session, user, link_minutes, base_url)
