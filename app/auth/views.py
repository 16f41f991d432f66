"""Auth endpoints: login/logout, one-time login links, the caller, API tokens, users."""

from __future__ import annotations

import hmac
from typing import Annotated, Any

from fastapi import APIRouter, Form, HTTPException, Query, Request, Response
from fastapi.responses import RedirectResponse
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.auth import service
from app.auth.deps import CSRF_COOKIE, SESSION_COOKIE, CurrentUser, SiteAdmin, check_csrf
from app.auth.models import Membership, User
from app.auth.pages import link_refused_page, switch_account_page, switch_refused_page
from app.auth.schemas import (
    ApiTokenCreate,
    ApiTokenCreated,
    ApiTokenRead,
    LoginLinkRead,
    LoginRequest,
    LoginResponse,
    MembershipBrief,
    MeRead,
    PasswordChange,
    UserCreate,
    UserRead,
    UserUpdate,
)
from app.config import Settings
from app.deps import DbId, SessionDep, SettingsDep
from app.errors import problem_responses
from app.ratelimit import Refused

router = APIRouter(tags=["auth"], responses=problem_responses(401, 403, 422))


def use_secure_cookies(request: Request, settings: Settings) -> bool:
    """Secure cookies when set so, when the public URL is https, or when the request
    came over https (directly, or as a trusted proxy's X-Forwarded-Proto says)."""
    return (
        settings.cookie_secure
        or settings.public_url.lower().startswith("https://")
        or request.url.scheme == "https"
    )


def _start_session(
    request: Request, response: Response, session: Session, user: User, settings: Settings
) -> str:
    plain = service.create_browser_session(session, user, settings.session_days)
    csrf = service.csrf_token_for(settings.secret_key, plain)
    max_age = settings.session_days * 86400
    secure = use_secure_cookies(request, settings)
    common = {"max_age": max_age, "secure": secure, "samesite": "lax"}
    response.set_cookie(SESSION_COOKIE, plain, httponly=True, path="/", **common)  # type: ignore[arg-type]
    # Readable by the page's script, which echoes it in the X-CSRF-Token header.
    response.set_cookie(CSRF_COOKIE, csrf, httponly=False, path="/", **common)  # type: ignore[arg-type]
    return csrf


@router.post("/auth/login", responses=problem_responses(401, 429))
def login(
    body: LoginRequest,
    request: Request,
    response: Response,
    session: SessionDep,
    settings: SettingsDep,
) -> LoginResponse:
    address = request.client.host if request.client is not None else None
    throttle: service.LoginThrottle = request.app.state.login_throttle
    try:
        user = throttle.attempt(session, body.email, body.password, address)
    except Refused as exc:
        raise HTTPException(
            429, f"too many failed logins: {exc.detail}", {"Retry-After": str(exc.retry_after)}
        ) from None
    if user is None:
        raise HTTPException(401, "wrong email or password")
    csrf = _start_session(request, response, session, user, settings)
    session.commit()
    return LoginResponse(user=UserRead.model_validate(user), csrf_token=csrf)


@router.post("/auth/logout", status_code=204, response_class=Response)
def logout(request: Request, session: SessionDep, settings: SettingsDep) -> Response:
    """End the browser session. Always clears the cookies, even of an expired session."""
    cookie = request.cookies.get(SESSION_COOKIE)
    if cookie and service.user_for_browser_session(session, cookie) is not None:
        check_csrf(request, settings, cookie)
        service.end_browser_session(session, cookie)
        session.commit()
    out = Response(status_code=204)
    out.delete_cookie(SESSION_COOKIE, path="/")
    out.delete_cookie(CSRF_COOKIE, path="/")
    return out


LinkToken = Annotated[str, Query(min_length=1, max_length=200)]
_HTML: dict[str, Any] = {"text/html": {}}
_LINK_PAGES: dict[int | str, dict[str, Any]] = {
    404: {"description": "Unknown link (an HTML page)", "content": _HTML},
    410: {"description": "Used or expired link (an HTML page)", "content": _HTML},
}


def _signed_in(request: Request, session: Session) -> tuple[User, str] | None:
    """The user of this browser's live session and its cookie, if any."""
    cookie = request.cookies.get(SESSION_COOKIE)
    user = service.user_for_browser_session(session, cookie) if cookie else None
    return (user, cookie) if user is not None and cookie else None


def _after_link(has_password: bool, project_id: int | None) -> str:
    """Where a link's user lands: the account screen to set a first password (and then
    the project the invitation was for, or Projects), else that project or Projects."""
    if not has_password:
        return "/#/account?set-password" + (f"&project={project_id}" if project_id else "")
    return f"/#/p/{project_id}/gallery" if project_id else "/"


def _sign_in_with_link(
    request: Request, session: Session, settings: Settings, token: str
) -> Response:
    try:
        link = service.consume_login_link(session, token)
    except service.LinkRefused as exc:
        session.rollback()
        return link_refused_page(exc.reason)
    user = link.user
    response = RedirectResponse(_after_link(user.has_password, link.project_id), status_code=303)
    _start_session(request, response, session, user, settings)
    session.commit()
    return response


@router.get(
    "/auth/login-link",
    status_code=303,
    response_class=RedirectResponse,
    responses={
        200: {"description": "Signed in as someone else: asks first", "content": _HTML},
        303: {"description": "Logged in; redirect to the web UI"},
        **_LINK_PAGES,
    },
)
def use_login_link(
    request: Request, session: SessionDep, settings: SettingsDep, token: LinkToken
) -> Response:
    """Sign in with a one-time link. A person without a password yet lands on the
    account screen to set one; a spent or expired link shows a page saying what next.
    A browser signed in as someone else is asked first (a page whose form posts back
    here), so that a link sent by someone else cannot swap the session silently."""
    current = _signed_in(request, session)
    if current is not None:
        try:
            target = service.peek_login_link(session, token)
        except service.LinkRefused as exc:
            return link_refused_page(exc.reason)
        if target.id != current[0].id:
            page = switch_account_page(
                current[0].email,
                target.email,
                token,
                service.csrf_token_for(settings.secret_key, current[1]),
            )
            page.headers["Cache-Control"] = "no-store"
            return page
    return _sign_in_with_link(request, session, settings, token)


@router.post(
    "/auth/login-link",
    status_code=303,
    response_class=RedirectResponse,
    responses={
        303: {"description": "Switched accounts; redirect to the web UI"},
        403: {"description": "Not confirmed from this browser (a page)", "content": _HTML},
        **_LINK_PAGES,
    },
)
def switch_with_login_link(
    request: Request,
    session: SessionDep,
    settings: SettingsDep,
    token: Annotated[str, Form(min_length=1, max_length=200)],
    csrf_token: Annotated[str, Form(max_length=200)] = "",
) -> Response:
    """The switch-account page's confirmation: ends this browser's session and signs
    in with the link. Only a form carrying the session's CSRF token is believed."""
    current = _signed_in(request, session)
    expected = service.csrf_token_for(settings.secret_key, current[1]) if current else ""
    if current is None or not hmac.compare_digest(csrf_token.encode(), expected.encode()):
        return switch_refused_page()
    service.end_browser_session(session, current[1])
    return _sign_in_with_link(request, session, settings, token)


@router.post(
    "/auth/password",
    status_code=204,
    response_class=Response,
    responses=problem_responses(422, 429),
)
def change_password(
    body: PasswordChange,
    request: Request,
    user: CurrentUser,
    session: SessionDep,
) -> Response:
    """Set a first password (none yet) or change it (give the current one, checked
    within the login limits: a stolen session must not become a way to guess it). The
    caller's other browser sessions end."""
    throttle: service.LoginThrottle = request.app.state.login_throttle
    address = request.client.host if request.client is not None else None
    try:
        keys = throttle.check(user.email, address)
    except Refused as exc:
        raise HTTPException(
            429, f"too many wrong passwords: {exc.detail}", {"Retry-After": str(exc.retry_after)}
        ) from None
    try:
        service.set_password(
            session,
            user,
            body.new_password,
            current_password=body.current_password,
            keep_session=request.cookies.get(SESSION_COOKIE),
        )
    except service.AuthError as exc:
        if isinstance(exc, service.WrongPassword):
            throttle.failed(keys)
        raise HTTPException(422, str(exc)) from None
    session.commit()
    return Response(status_code=204)


@router.get("/auth/me")
def me(user: CurrentUser, session: SessionDep, settings: SettingsDep) -> MeRead:
    rows = session.scalars(
        select(Membership).where(Membership.user_id == user.id).order_by(Membership.project_id)
    )
    return MeRead(
        **UserRead.model_validate(user).model_dump(),
        can_create_projects=service.may_create_projects(user, settings.project_creators),
        can_invite_new_people=service.may_invite_new_people(
            user, settings.project_admins_may_invite
        ),
        memberships=[MembershipBrief(project_id=m.project_id, role=m.role) for m in rows],  # type: ignore[arg-type]
    )


@router.get("/auth/tokens")
def list_tokens(user: CurrentUser, session: SessionDep) -> list[ApiTokenRead]:
    return [ApiTokenRead.model_validate(t) for t in service.list_api_tokens(session, user)]


@router.post("/auth/tokens", status_code=201, responses=problem_responses(409))
def create_token(
    body: ApiTokenCreate, user: CurrentUser, session: SessionDep, settings: SettingsDep
) -> ApiTokenCreated:
    """A new API token; 409 when the caller already holds as many live ones as
    Settings.api_tokens_per_user allows (revoke one first)."""
    try:
        token, plain = service.create_api_token(
            session,
            user,
            body.name,
            expires_in_days=body.expires_in_days,
            limit=settings.api_tokens_per_user,
        )
    except service.TooManyTokens as exc:
        raise HTTPException(409, str(exc)) from None
    session.commit()
    return ApiTokenCreated(**ApiTokenRead.model_validate(token).model_dump(), token=plain)


@router.delete(
    "/auth/tokens/{token_id}",
    status_code=204,
    response_class=Response,
    responses=problem_responses(404),
)
def revoke_token(token_id: DbId, user: CurrentUser, session: SessionDep) -> Response:
    if service.revoke_api_token(session, user, token_id) is None:
        raise HTTPException(404, f"token {token_id} not found")
    session.commit()
    return Response(status_code=204)


@router.get("/users")
def list_users(_: SiteAdmin, session: SessionDep) -> list[UserRead]:
    return [UserRead.model_validate(u) for u in session.scalars(select(User).order_by(User.id))]


@router.post("/users", status_code=201, responses=problem_responses(409))
def create_user(body: UserCreate, _: SiteAdmin, session: SessionDep) -> UserRead:
    try:
        user = service.create_user(
            session,
            body.email,
            body.password,
            is_admin=body.is_admin,
            may_create_projects=body.may_create_projects,
            display_name=body.display_name,
        )
    except service.AuthError as exc:
        raise HTTPException(409 if "exists" in str(exc) else 422, str(exc)) from exc
    session.commit()
    return UserRead.model_validate(user)


@router.patch("/users/{user_id}", responses=problem_responses(404, 409))
def update_user(user_id: DbId, body: UserUpdate, admin: SiteAdmin, session: SessionDep) -> UserRead:
    """Deactivate or reactivate a user (a deactivated user's sessions, API tokens and
    login links stop working at once); allow or stop their creating projects."""
    user = _user_or_404(session, user_id)
    if body.may_create_projects is not None:
        user.may_create_projects = body.may_create_projects
    if body.is_active is not None:
        if user.id == admin.id and not body.is_active:
            raise HTTPException(409, "you cannot deactivate yourself")
        service.set_active(session, user, body.is_active)
    session.commit()
    return UserRead.model_validate(user)


@router.post("/users/{user_id}/login-link", status_code=201, responses=problem_responses(404))
def make_login_link(
    user_id: DbId,
    _: SiteAdmin,
    session: SessionDep,
    settings: SettingsDep,
) -> LoginLinkRead:
    """A one-time sign-in link (e.g. to reset a forgotten password: the user signs in
    with it and sets a new one on the account screen)."""
    user = _user_or_404(session, user_id)
    link = service.issue_login_link(session, user, settings.login_link_minutes, settings.base_url())
    session.commit()
    return LoginLinkRead(
        url=link.url, expires_at=link.expires_at, warning=settings.local_links_warning()
    )


def _user_or_404(session: Session, user_id: int) -> User:
    user = session.get(User, user_id)
    if user is None:
        raise HTTPException(404, f"user {user_id} not found")
    return user
