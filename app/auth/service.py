"""Users, password checks, API tokens, browser sessions and one-time login links.

Services take a session and leave committing to the caller.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import hmac
import secrets
from dataclasses import dataclass

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError
from sqlalchemy import delete, func, select, update
from sqlalchemy.orm import Session, joinedload

from app.auth.models import (
    ApiToken,
    BrowserSession,
    LinkPurpose,
    LoginLink,
    Membership,
    Role,
    User,
)
from app.db import utcnow
from app.ratelimit import RateLimiter, Refused

_hasher = PasswordHasher()
_dummy_hashes: dict[int, str] = {}
TOKEN_PREFIX = "sgt_"
MIN_PASSWORD_LENGTH = 8


class AuthError(Exception):
    """A user-facing auth problem (message is safe to show)."""


class WrongPassword(AuthError):
    """The password given to confirm a change is not the user's."""


def hash_secret(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def normalise_email(email: str) -> str:
    return email.strip().lower()


def hash_password(password: str) -> str:
    if len(password) < MIN_PASSWORD_LENGTH:
        raise AuthError(f"password must have at least {MIN_PASSWORD_LENGTH} characters")
    return _hasher.hash(password)


def _dummy_hash() -> str:
    # Verifying against this when the email is unknown keeps the timing the same.
    key = id(_hasher)
    if key not in _dummy_hashes:
        _dummy_hashes[key] = _hasher.hash("not-a-real-password")
    return _dummy_hashes[key]


def verify_password(password_hash: str | None, password: str) -> bool:
    try:
        return _hasher.verify(password_hash or _dummy_hash(), password) and bool(password_hash)
    except (VerificationError, InvalidHashError):
        return False


def get_user_by_email(session: Session, email: str) -> User | None:
    return session.scalar(select(User).where(User.email == normalise_email(email)))


def create_user(
    session: Session,
    email: str,
    password: str | None = None,
    *,
    is_admin: bool = False,
    may_create_projects: bool = False,
    display_name: str = "",
) -> User:
    email = normalise_email(email)
    if "@" not in email or len(email) > 320:
        raise AuthError(f"not an email address: {email!r}")
    if get_user_by_email(session, email) is not None:
        raise AuthError(f"a user with email {email} already exists")
    user = User(
        email=email,
        display_name=display_name or email.split("@", 1)[0],
        password_hash=hash_password(password) if password is not None else None,
        is_admin=is_admin,
        may_create_projects=may_create_projects,
    )
    session.add(user)
    session.flush()
    return user


def authenticate(session: Session, email: str, password: str) -> User | None:
    user = get_user_by_email(session, email)
    ok = verify_password(user.password_hash if user else None, password)
    if user is None or not ok or not user.is_active:
        return None
    if _hasher.check_needs_rehash(user.password_hash or ""):
        user.password_hash = _hasher.hash(password)
    return user


@dataclass
class LoginThrottle:
    """Limits on failed logins, so that guessing stays slow without letting anyone lock
    an account's owner out.

    ``pair`` counts failures per (account, client address): one address that hammers
    an account is refused, even with the right password. ``account`` counts failures
    per account from every address: once it is spent the account is under attack, and
    only addresses that have not failed on it lately (``recent``, one failure per
    quiet window) may try. So the owner, from an address of their own, still gets in
    with the right password, and each guessing address gets one try per window. A
    refused attempt is not checked and not counted.
    """

    pair: RateLimiter
    account: RateLimiter
    recent: RateLimiter

    def check(self, email: str, address: str | None) -> tuple[str, str]:
        """Raise Refused (429) when this address may not try now; returns the keys to
        pass to ``failed`` when the password then turns out wrong."""
        account_key = normalise_email(email)
        pair_key = f"{account_key}|{address or '-'}"
        self.pair.check(pair_key)
        if self.account.would_refuse(account_key):
            try:
                self.recent.check(pair_key)
            except Refused as exc:
                raise Refused(
                    "this account has had many failed logins from several addresses, and "
                    "this address failed on it lately; the right password still signs in "
                    f"from an address without recent failures; retry in {exc.retry_after} s",
                    exc.retry_after,
                ) from None
        return pair_key, account_key

    def failed(self, keys: tuple[str, str]) -> None:
        self.pair.spend(keys[0])
        self.account.spend(keys[1])
        self.recent.spend(keys[0])

    def attempt(
        self, session: Session, email: str, password: str, address: str | None
    ) -> User | None:
        """``authenticate`` within the limits; raises Refused (429) past them."""
        keys = self.check(email, address)
        user = authenticate(session, email, password)
        if user is None:
            self.failed(keys)
        return user


def may_create_projects(user: User, creators: str) -> bool:
    """Whether ``user`` may create a project (``creators``: Settings.project_creators)."""
    return creators == "everyone" or user.is_admin or user.may_create_projects


def may_invite_new_people(user: User, project_admins_may_invite: bool) -> bool:
    """Whether a project admin ``user`` may invite people who have no account yet
    (an invitation makes the account)."""
    return user.is_admin or project_admins_may_invite


def count_users(session: Session) -> int:
    return int(session.scalar(select(func.count()).select_from(User)) or 0)


# --- API tokens ---------------------------------------------------------------


class TooManyTokens(AuthError):
    """The user holds as many live API tokens as one account may."""


def live_api_tokens(session: Session, user: User) -> int:
    now = utcnow()
    return int(
        session.scalar(
            select(func.count())
            .select_from(ApiToken)
            .where(
                ApiToken.user_id == user.id,
                ApiToken.revoked_at.is_(None),
                (ApiToken.expires_at.is_(None)) | (ApiToken.expires_at > now),
            )
        )
        or 0
    )


def create_api_token(
    session: Session,
    user: User,
    name: str,
    *,
    expires_in_days: int | None = None,
    limit: int | None = None,
) -> tuple[ApiToken, str]:
    """A new token (valid until revoked, or for ``expires_in_days``); the plain value
    is returned once and only its hash is stored. With ``limit``, raise TooManyTokens
    when the user already holds that many live ones (the user's row is locked first,
    so parallel requests on PostgreSQL cannot both pass the count)."""
    if limit is not None:
        session.execute(select(User.id).where(User.id == user.id).with_for_update())
        if live_api_tokens(session, user) >= limit:
            raise TooManyTokens(
                f"you already have {limit} live API tokens, the most one account may hold; "
                "revoke one you no longer use (Revoke on the account screen, or DELETE "
                "/api/v1/auth/tokens/{id}) and try again"
            )
    plain = TOKEN_PREFIX + secrets.token_urlsafe(32)
    expires_at = utcnow() + dt.timedelta(days=expires_in_days) if expires_in_days else None
    token = ApiToken(
        user_id=user.id,
        name=name,
        token_hash=hash_secret(plain),
        prefix=plain[:12],
        expires_at=expires_at,
    )
    session.add(token)
    session.flush()
    return token, plain


def user_for_api_token(session: Session, plain: str) -> User | None:
    # The user in the same query: this runs on every API request.
    token = session.scalar(
        select(ApiToken)
        .options(joinedload(ApiToken.user))
        .where(ApiToken.token_hash == hash_secret(plain))
    )
    now = utcnow()
    if token is None or token.revoked_at is not None or not token.user.is_active:
        return None
    if token.expires_at is not None and token.expires_at <= now:
        return None
    # Write at most once a minute: every request touching a row would serialise on SQLite.
    if token.last_used_at is None or now - token.last_used_at > dt.timedelta(minutes=1):
        token.last_used_at = now
    return token.user


def list_api_tokens(session: Session, user: User) -> list[ApiToken]:
    return list(
        session.scalars(select(ApiToken).where(ApiToken.user_id == user.id).order_by(ApiToken.id))
    )


def revoke_api_token(session: Session, user: User, token_id: int) -> ApiToken | None:
    token = session.get(ApiToken, token_id)
    if token is None or token.user_id != user.id:
        return None
    if token.revoked_at is None:
        token.revoked_at = utcnow()
    return token


# --- browser sessions ---------------------------------------------------------


def purge_expired_sessions(session: Session) -> int:
    """Delete browser sessions past their expiry (run whenever one is created, so the
    table stays the size of the live ones)."""
    removed = session.execute(delete(BrowserSession).where(BrowserSession.expires_at < utcnow()))
    return int(getattr(removed, "rowcount", 0) or 0)


def create_browser_session(session: Session, user: User, days: int) -> str:
    purge_expired_sessions(session)
    plain = secrets.token_urlsafe(32)
    session.add(
        BrowserSession(
            user_id=user.id,
            token_hash=hash_secret(plain),
            expires_at=utcnow() + dt.timedelta(days=days),
        )
    )
    session.flush()
    return plain


def user_for_browser_session(session: Session, plain: str) -> User | None:
    row = session.scalar(
        select(BrowserSession)
        .options(joinedload(BrowserSession.user))
        .where(BrowserSession.token_hash == hash_secret(plain))
    )
    if row is None or row.expires_at <= utcnow() or not row.user.is_active:
        return None
    return row.user


def end_browser_session(session: Session, plain: str) -> None:
    row = session.scalar(
        select(BrowserSession).where(BrowserSession.token_hash == hash_secret(plain))
    )
    if row is not None:
        session.delete(row)


def csrf_token_for(secret_key: str, session_token: str) -> str:
    """The CSRF token bound to a browser session (HMAC, so it cannot be forged)."""
    return hmac.new(secret_key.encode(), session_token.encode(), hashlib.sha256).hexdigest()


# --- one-time login links -----------------------------------------------------


def spend_login_links(session: Session, user: User) -> None:
    """Spend every unused sign-in link of ``user`` (a newer link, or a new password,
    makes the older links worthless)."""
    session.execute(
        update(LoginLink)
        .where(
            LoginLink.user_id == user.id,
            LoginLink.used_at.is_(None),
            LoginLink.purpose == LinkPurpose.sign_in.value,
        )
        .values(used_at=utcnow())
        .execution_options(synchronize_session=False)
    )


def create_login_link(
    session: Session,
    user: User,
    minutes: int,
    purpose: LinkPurpose = LinkPurpose.sign_in,
    project_id: int | None = None,
) -> str:
    """A new one-time link (``project_id``: the project an invitation was for); a
    sign-in link spends the user's older ones."""
    if purpose == LinkPurpose.sign_in:
        spend_login_links(session, user)
    plain = secrets.token_urlsafe(32)
    session.add(
        LoginLink(
            user_id=user.id,
            token_hash=hash_secret(plain),
            expires_at=utcnow() + dt.timedelta(minutes=minutes),
            purpose=purpose.value,
            project_id=project_id,
        )
    )
    session.flush()
    return plain


def login_link_url(base_url: str, plain: str) -> str:
    """The address a person opens to use a login link (``base_url``: the service's
    public URL, see Settings.base_url)."""
    return f"{base_url.rstrip('/')}/api/v1/auth/login-link?token={plain}"


@dataclass
class IssuedLink:
    url: str
    expires_at: dt.datetime


def issue_login_link(
    session: Session,
    user: User,
    minutes: int,
    base_url: str,
    purpose: LinkPurpose = LinkPurpose.sign_in,
    project_id: int | None = None,
) -> IssuedLink:
    """A new one-time login link for ``user``, as shown to whoever passes it on."""
    plain = create_login_link(session, user, minutes, purpose, project_id)
    return IssuedLink(
        url=login_link_url(base_url, plain), expires_at=utcnow() + dt.timedelta(minutes=minutes)
    )


class LinkRefused(Exception):
    """A login link that cannot be used; ``reason`` is one of unknown, used, expired,
    inactive, or welcome (an invitation of someone who already has an account: it
    signs nobody in)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def _refusal(link: LoginLink | None, now: dt.datetime) -> str | None:
    if link is None:
        return "unknown"
    if link.used_at is not None:
        return "used"
    if link.expires_at <= now:
        return "expired"
    if not link.user.is_active:
        return "inactive"
    return None


def peek_login_link(session: Session, plain: str) -> User:
    """The user a usable sign-in link would sign in, without spending it; raise
    LinkRefused otherwise."""
    link = session.scalar(select(LoginLink).where(LoginLink.token_hash == hash_secret(plain)))
    reason = _refusal(link, utcnow())
    if reason is not None:
        raise LinkRefused(reason)
    assert link is not None
    if link.purpose != LinkPurpose.sign_in.value:
        raise LinkRefused(link.purpose)
    return link.user


def consume_login_link(session: Session, plain: str) -> LoginLink:
    """Spend a one-time login link and return it (its user signs in); raise LinkRefused
    otherwise.
    Using a sign-in link spends the user's other unused ones too.

    Spending is one conditional UPDATE (unused and unexpired -> used), so of parallel
    requests with the same link exactly one changes the row and wins: SQLite takes
    its writers one at a time and PostgreSQL re-checks the condition on the locked
    row. The caller commits."""
    token_hash = hash_secret(plain)
    now = utcnow()
    spent = session.execute(
        update(LoginLink)
        .where(
            LoginLink.token_hash == token_hash,
            LoginLink.used_at.is_(None),
            LoginLink.expires_at > now,
        )
        .values(used_at=now)
        .execution_options(synchronize_session=False)
    )
    link = session.scalar(
        select(LoginLink)
        .where(LoginLink.token_hash == token_hash)
        .execution_options(populate_existing=True)
    )
    if getattr(spent, "rowcount", 0) != 1 or link is None:
        raise LinkRefused(_refusal(link, now) or "used")
    if not link.user.is_active:
        raise LinkRefused("inactive")
    if link.purpose != LinkPurpose.sign_in.value:
        raise LinkRefused(link.purpose)
    spend_login_links(session, link.user)
    return link


# --- account changes ----------------------------------------------------------


def set_password(
    session: Session,
    user: User,
    new_password: str,
    *,
    current_password: str | None,
    keep_session: str | None,
) -> None:
    """Set or change ``user``'s password. Changing one needs the current password; a
    user without one (fresh from a login link) sets it without. The user's other
    browser sessions end (whoever knew the old password is signed out) and unused
    sign-in links are spent; the session ``keep_session`` names stays."""
    if user.has_password and not verify_password(user.password_hash, current_password or ""):
        raise WrongPassword("the current password is wrong")
    user.password_hash = hash_password(new_password)
    spend_login_links(session, user)
    others = delete(BrowserSession).where(BrowserSession.user_id == user.id)
    if keep_session is not None:
        others = others.where(BrowserSession.token_hash != hash_secret(keep_session))
    session.execute(others)


def set_active(session: Session, user: User, active: bool) -> None:
    """Deactivate (or reactivate) a user. A deactivated user's sessions are deleted
    and their tokens and links stop working at once (every check reads is_active)."""
    user.is_active = active
    if not active:
        session.execute(delete(BrowserSession).where(BrowserSession.user_id == user.id))


# --- memberships --------------------------------------------------------------


def membership(session: Session, project_id: int, user_id: int) -> Membership | None:
    return session.scalar(
        select(Membership).where(Membership.project_id == project_id, Membership.user_id == user_id)
    )


def effective_role(session: Session, user: User, project_id: int) -> Role | None:
    """The user's role in the project; site admins act as project admins everywhere."""
    if user.is_admin:
        return Role.admin
    member = membership(session, project_id, user.id)
    return Role(member.role) if member is not None else None
