"""Request and response bodies of the auth endpoints."""

from __future__ import annotations

import datetime as dt

from pydantic import BaseModel, ConfigDict, Field

from app.auth.models import Role


class LoginRequest(BaseModel):
    email: str = Field(max_length=320)
    password: str = Field(max_length=1024)


class UserRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    email: str
    display_name: str
    is_admin: bool
    is_active: bool
    # Allowed by a site admin to create projects (site admins always may).
    may_create_projects: bool
    # False until the person sets one from a sign-in link.
    has_password: bool
    created_at: dt.datetime


class MembershipBrief(BaseModel):
    project_id: int
    role: Role


class MeRead(UserRead):
    memberships: list[MembershipBrief]
    # What the site's settings and this account allow: the web UI explains what not.
    can_create_projects: bool
    can_invite_new_people: bool


class LoginResponse(BaseModel):
    user: UserRead
    # Send this back as the X-CSRF-Token header on unsafe requests (also in a cookie).
    csrf_token: str


class UserCreate(BaseModel):
    email: str = Field(max_length=320)
    password: str | None = Field(default=None, min_length=8, max_length=1024)
    display_name: str = Field(default="", max_length=200)
    is_admin: bool = False
    may_create_projects: bool = False


class UserUpdate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    is_active: bool | None = None
    may_create_projects: bool | None = None


class PasswordChange(BaseModel):
    # Needed to change an existing password; absent when setting the first one.
    current_password: str | None = Field(default=None, max_length=1024)
    new_password: str = Field(min_length=8, max_length=1024)


class LoginLinkRead(BaseModel):
    url: str
    expires_at: dt.datetime
    # Set when the link names the server itself (no public URL): what to change.
    warning: str | None = None


class ApiTokenCreate(BaseModel):
    name: str = Field(default="", max_length=200)
    # None: valid until revoked.
    expires_in_days: int | None = Field(default=None, ge=1, le=3650)


class ApiTokenRead(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    name: str
    prefix: str
    created_at: dt.datetime
    last_used_at: dt.datetime | None
    revoked_at: dt.datetime | None
    expires_at: dt.datetime | None


class ApiTokenCreated(ApiTokenRead):
    # Shown once: only a hash is stored.
    token: str
