"""Errors as RFC 9457 ``application/problem+json`` with a request id, and JSON logs.

Every response carries ``X-Request-ID`` (the client's, when it sent a sane one); every
problem body carries the same id, so a user's report can be matched to the log line.
"""

from __future__ import annotations

import contextvars
import json
import logging
import re
import secrets
import sys
import time
from collections.abc import Mapping
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from sqlalchemy.exc import DataError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.queue import QueueUnavailable
from app.storage.base import StorageFull

PROBLEM_JSON = "application/problem+json"
REQUEST_ID_HEADER = "X-Request-ID"
_REQUEST_ID_RE = re.compile(r"[A-Za-z0-9._-]{1,128}")

INTERNAL_ERROR = "internal server error; quote the request id when reporting it"
DATABASE_FULL = (
    "the database's disk is full, so nothing was saved; free some space (or ask the "
    "administrator to) and try again"
)
DATABASE_DOWN = (
    "the database is not answering (it may be restarting), so nothing was saved; "
    "retry in a few seconds"
)
# SQLite's SQLITE_FULL message, and PostgreSQL's disk_full condition (SQLSTATE 53100).
_SQLITE_FULL = "database or disk is full"
_PG_DISK_FULL = "53100"
# PostgreSQL conditions that mean "not reachable now, try again": class 08 (connection
# exception), 57P01-57P03 (shut down by the administrator, crash, cannot connect now).
_PG_UNAVAILABLE_CLASS = "08"
_PG_UNAVAILABLE = {"57P01", "57P02", "57P03"}
# SQLite's busy database (another writer held it past the busy timeout).
_SQLITE_BUSY = "database is locked"
# Seconds a client should wait before retrying after a 503 for a dependency that is down.
RETRY_AFTER_S = 5

request_id_var: contextvars.ContextVar[str] = contextvars.ContextVar("request_id", default="-")
log = logging.getLogger("app.request")


class Problem(BaseModel):
    """The problem+json body (RFC 9457) every error response has."""

    type: str = "about:blank"
    title: str
    status: int
    detail: str = ""
    instance: str = ""
    request_id: str = ""
    errors: list[dict[str, Any]] | None = None


class ProblemError(Exception):
    """Raise from services for an error response with extra members (e.g. the current
    state of a stale resource)."""

    def __init__(self, status: int, detail: str, **extra: Any) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.extra = extra


def problem_response(
    request: Request | None,
    status: int,
    detail: str,
    *,
    headers: Mapping[str, str] | None = None,
    instance: str | None = None,
    **extra: Any,
) -> JSONResponse:
    try:
        title = HTTPStatus(status).phrase
    except ValueError:
        title = "Error"
    body: dict[str, Any] = {
        "type": "about:blank",
        "title": title,
        "status": status,
        "detail": detail,
        "instance": instance if instance is not None else (request.url.path if request else ""),
        "request_id": request_id_var.get(),
    }
    body.update(jsonable_encoder(extra))
    return JSONResponse(
        body, status_code=status, media_type=PROBLEM_JSON, headers=dict(headers or {})
    )


def problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses=`` entries for problem+json errors (see document_problems)."""
    return {status: {"model": Problem, "description": "Problem"} for status in statuses}


def _validation_errors(exc: RequestValidationError) -> list[dict[str, Any]]:
    errors = []
    for error in exc.errors():
        # Inputs can be huge or binary; the location and message say enough.
        errors.append(
            {
                "loc": [str(part) for part in error.get("loc", ())],
                "msg": str(error.get("msg", "")),
                "type": str(error.get("type", "")),
            }
        )
    return errors


def document_problems(app: FastAPI) -> None:
    """Make the OpenAPI document say what the service sends: every 4xx/5xx response
    (FastAPI's automatic 422 included) is ``application/problem+json`` with Problem."""
    from fastapi.openapi.utils import get_openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        document = get_openapi(
            title=app.title,
            version=app.version,
            description=app.description,
            routes=app.routes,
        )
        schemas = document.setdefault("components", {}).setdefault("schemas", {})
        schemas["Problem"] = Problem.model_json_schema(ref_template="#/components/schemas/{model}")
        problem = {PROBLEM_JSON: {"schema": {"$ref": "#/components/schemas/Problem"}}}
        for methods in document.get("paths", {}).values():
            for operation in methods.values():
                for code, response in operation.get("responses", {}).items():
                    if code[:1] in ("4", "5"):
                        # A route may also answer a browser with an HTML page.
                        html = {
                            k: v for k, v in response.get("content", {}).items() if k == "text/html"
                        }
                        response["content"] = {**problem, **html}
        for name in ("HTTPValidationError", "ValidationError"):
            schemas.pop(name, None)
        app.openapi_schema = document
        return document

    app.openapi = openapi  # type: ignore[method-assign]


def database_full(exc: OperationalError) -> bool:
    """Whether the database refused a write because its disk is full."""
    orig = exc.orig
    return _SQLITE_FULL in str(orig) or getattr(orig, "sqlstate", None) == _PG_DISK_FULL


def database_unavailable(exc: OperationalError) -> bool:
    """Whether the database could not be reached (down, restarting, connection lost)
    rather than refusing this request: worth a retry, so 503 and not 500."""
    if exc.connection_invalidated:
        return True
    orig = exc.orig
    sqlstate = getattr(orig, "sqlstate", None)
    if sqlstate is None:
        # psycopg raises a bare OperationalError for a refused or lost connection.
        return type(orig).__module__.startswith("psycopg") or _SQLITE_BUSY in str(orig)
    return str(sqlstate).startswith(_PG_UNAVAILABLE_CLASS) or sqlstate in _PG_UNAVAILABLE


def retry_later(request: Request, detail: str) -> JSONResponse:
    """503 with Retry-After: a dependency is down for now, and the request did nothing."""
    return problem_response(request, 503, detail, headers={"Retry-After": str(RETRY_AFTER_S)})


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        detail = exc.detail if isinstance(exc.detail, str) else json.dumps(exc.detail)
        return problem_response(request, exc.status_code, detail, headers=exc.headers)

    @app.exception_handler(ProblemError)
    async def problem_error(request: Request, exc: ProblemError) -> JSONResponse:
        return problem_response(request, exc.status, exc.detail, **exc.extra)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = _validation_errors(exc)
        first = errors[0] if errors else {"loc": [], "msg": "invalid request"}
        loc = ".".join(first["loc"])
        detail = f"{loc}: {first['msg']}" if loc else str(first["msg"])
        return problem_response(request, 422, detail, errors=errors)

    @app.exception_handler(DataError)
    async def data_error(request: Request, exc: DataError) -> JSONResponse:
        # e.g. a NUL byte in text (PostgreSQL refuses it) or a number out of range.
        log.info("database refused a value", extra={"error": str(exc.orig)[:200]})
        return problem_response(
            request, 422, "a value in the request cannot be stored (NUL byte or out of range)"
        )

    @app.exception_handler(StorageFull)
    async def storage_full(request: Request, exc: StorageFull) -> JSONResponse:
        log.error("the file store is full", extra={"path": request.url.path})
        return problem_response(request, 507, str(exc))

    @app.exception_handler(OperationalError)
    async def database_error(request: Request, exc: OperationalError) -> JSONResponse:
        if database_full(exc):
            log.error("the database's disk is full", extra={"path": request.url.path})
            return problem_response(request, 507, DATABASE_FULL)
        if database_unavailable(exc):
            log.warning(
                "database unavailable",
                extra={"path": request.url.path, "error": str(exc.orig)[:200]},
            )
            return retry_later(request, DATABASE_DOWN)
        log.exception("database error", extra={"path": request.url.path})
        return problem_response(request, 500, INTERNAL_ERROR)

    @app.exception_handler(PoolTimeout)
    async def pool_exhausted(request: Request, exc: PoolTimeout) -> JSONResponse:
        log.warning("no database connection free", extra={"path": request.url.path})
        return retry_later(
            request, "the service is busy (no database connection free); retry shortly"
        )

    @app.exception_handler(QueueUnavailable)
    async def queue_unavailable(request: Request, exc: QueueUnavailable) -> JSONResponse:
        log.warning("job queue unavailable", extra={"path": request.url.path})
        return retry_later(request, exc.detail)

    @app.exception_handler(Exception)
    async def unhandled_error(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error", extra={"path": request.url.path})
        return problem_response(request, 500, INTERNAL_ERROR)


class RequestIdMiddleware:
    """Pure ASGI middleware (no body buffering, so streaming uploads stay streamed).

    Installed outermost (see ``install_outermost``) so that it also sees the plain-text
    errors Starlette's own middleware sends (413 body limit, 500) and turns them into
    problems with the request id.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        incoming = ""
        for name, value in scope.get("headers", []):
            if name == b"x-request-id":
                incoming = value.decode("latin-1")
        request_id = incoming if _REQUEST_ID_RE.fullmatch(incoming) else secrets.token_hex(8)
        token = request_id_var.set(request_id)
        started = time.perf_counter()
        status = 500
        response_started = False
        plain_error: list[bytes] | None = None

        async def send_problem(code: int, detail: str) -> None:
            response = problem_response(None, code, detail, instance=str(scope.get("path", "")))
            await response(scope, receive, send_with_id)

        async def send_with_id(message: Message) -> None:
            nonlocal status, response_started, plain_error
            if message["type"] == "http.response.start":
                status = message["status"]
                headers = list(message.get("headers", []))
                content_type = dict(headers).get(b"content-type", b"")
                if status >= 400 and content_type.startswith(b"text/plain"):
                    plain_error = []  # rewritten as a problem once the body is in
                    return
                response_started = True
                headers.append((b"x-request-id", request_id.encode()))
                message["headers"] = headers
            elif message["type"] == "http.response.body" and plain_error is not None:
                plain_error.append(message.get("body", b""))
                if not message.get("more_body", False):
                    text = b"".join(plain_error).decode("utf-8", "replace")[:500]
                    plain_error = None
                    await send_problem(status, text or HTTPStatus(status).phrase)
                return
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        except Exception:
            if response_started:
                # The error handler already answered (and logged); nothing left to say.
                return
            log.exception("unhandled error", extra={"path": scope.get("path")})
            await send_problem(500, INTERNAL_ERROR)
        finally:
            log.info(
                "request",
                extra={
                    "method": scope.get("method"),
                    "path": scope.get("path"),
                    "status": status,
                    "duration_ms": round((time.perf_counter() - started) * 1000, 2),
                },
            )
            request_id_var.reset(token)


def install_outermost(app: FastAPI) -> None:
    """Wrap the whole middleware stack (Starlette's error middleware included)."""
    build = app.build_middleware_stack

    def build_with_request_id() -> ASGIApp:
        return RequestIdMiddleware(build())

    app.build_middleware_stack = build_with_request_id  # type: ignore[method-assign]


_STANDARD_ATTRS = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {
    "message",
    "asctime",
    "color_message",  # uvicorn's ANSI-coloured copy of the message
}


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message, request id, extras."""

    def format(self, record: logging.LogRecord) -> str:
        entry: dict[str, Any] = {
            "time": self.formatTime(record, "%Y-%m-%dT%H:%M:%S%z"),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
            "request_id": request_id_var.get(),
        }
        for key, value in vars(record).items():
            if key not in _STANDARD_ATTRS and not key.startswith("_"):
                entry[key] = value
        if record.exc_info:
            entry["exception"] = self.formatException(record.exc_info)
        return json.dumps(entry, default=str)


def configure_logging(level: str = "INFO") -> None:
    """JSON logs on stderr for the service loggers (idempotent)."""
    root = logging.getLogger("app")
    if not any(isinstance(h.formatter, JsonFormatter) for h in root.handlers):
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(JsonFormatter())
        root.addHandler(handler)
    root.setLevel(level.upper())
    root.propagate = False
