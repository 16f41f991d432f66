"""Add a person to a project by e-mail, and invite them with a one-time link.

Both answer the same whether or not the e-mail has an account, so that a project
admin cannot use them to learn who has one: a missing account is made (with no
password, so nobody can use it until its owner gets a sign-in link), and an invite's
link for an existing account signs nobody in but tells its owner to sign in as usual.
"""

from __future__ import annotations

from sqlalchemy.orm import Session

from app.auth import service as auth_service
from app.auth.models import LinkPurpose, Role, User
from app.errors import ProblemError
from app.projects import service as projects_service
from app.projects.models import Project


def add_person(
    session: Session, project: Project, email: str, role: Role, *, max_members: int
) -> tuple[User, bool]:
    """Make the account for ``email`` a member of ``project`` (making the account, with
    no password, when there is none); returns it and whether it was made here. The
    caller commits."""
    user = auth_service.get_user_by_email(session, email)
    made = user is None
    if user is None:
        try:
            user = auth_service.create_user(session, email)
        except auth_service.AuthError as exc:
            raise ProblemError(422, str(exc)) from None
    projects_service.add_member(session, project, user, role, max_members=max_members)
    return user, made


def invite_member(
    session: Session,
    project: Project,
    email: str,
    role: Role,
    *,
    link_minutes: int,
    base_url: str,
    max_members: int,
) -> auth_service.IssuedLink:
    """Add ``email`` to ``project`` and return a one-time link to pass on: for an
    account made here it signs the person in once, to set their password; for one
    that existed it only says so. Once in, they land in ``project``. The caller
    commits."""
    user, made = add_person(session, project, email, role, max_members=max_members)
    purpose = LinkPurpose.sign_in if made else LinkPurpose.welcome
    return auth_service.issue_login_link(
        session, user, link_minutes, base_url, purpose, project_id=project.id
    )
