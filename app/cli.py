"""The ``seagrass`` console script: service commands plus the ml library's commands.

Service command groups register through ``SERVICE_COMMAND_MODULES``: each module
exposes ``register(subparsers)`` like the ml CLI modules do. Add yours to the list
(a module that does not exist yet is skipped).
"""

from __future__ import annotations

import argparse
import getpass
import importlib
import signal
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING

from ml.cli import COMMAND_MODULES as ML_COMMAND_MODULES
from ml.cli import register_modules, run_parsed
from ml.errors import SeagrassError

if TYPE_CHECKING:
    from app.config import Settings

    SubParsers = argparse._SubParsersAction[argparse.ArgumentParser]

SERVICE_COMMAND_MODULES: list[str] = [
    "app.imports.cli",  # seagrass import (H4b)
    "app.worker_cli",  # seagrass worker (H5)
    "app.installation.cli",  # seagrass weights
]


# uvicorn's own messages as JSON lines too, like the service's.
UVICORN_LOG_CONFIG: dict[str, object] = {
    "version": 1,
    "disable_existing_loggers": False,
    "formatters": {"json": {"()": "app.errors.JsonFormatter"}},
    "handlers": {
        "json": {
            "class": "logging.StreamHandler",
            "formatter": "json",
            "stream": "ext://sys.stderr",
        }
    },
    "loggers": {"uvicorn": {"handlers": ["json"], "level": "INFO", "propagate": False}},
}


def _settings() -> Settings:
    from app.config import get_settings

    return get_settings()


def _first_start_admin(database_url: str, base_url: str) -> str | None:
    """On an empty database: create an admin and return a one-time login link."""
    from app.auth import service
    from app.auth.views import login_link_url
    from app.config import get_settings
    from app.db import create_db_engine, make_sessionmaker

    settings = get_settings()
    engine = create_db_engine(database_url)
    try:
        with make_sessionmaker(engine)() as session:
            if service.count_users(session) > 0:
                return None
            user = service.create_user(
                session, "admin@localhost", None, is_admin=True, display_name="admin"
            )
            plain = service.create_login_link(session, user, settings.login_link_minutes)
            session.commit()
    finally:
        engine.dispose()
    return login_link_url(settings.model_copy(update={"public_url": base_url}), plain)


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    from app import migrate

    settings = _settings()
    if args.no_migrate:
        # Replicas behind a one-off migrate step: refuse an out-of-date schema instead
        # of racing each other to upgrade it.
        current, head = migrate.current_revision(settings.database_url), migrate.head_revision()
        if current != head:
            print(
                f"error: the database is at revision {current or '(empty)'} but this version "
                f"needs {head}; run `seagrass db upgrade` first (or serve without --no-migrate)",
                file=sys.stderr,
            )
            return 1
    else:
        migrate.upgrade(settings.database_url)
    base_url = settings.public_url.rstrip("/") or f"http://{args.host}:{args.port}"
    link = _first_start_admin(settings.database_url, base_url)
    if link is not None:
        print("Created the first user, admin@localhost (site admin).", flush=True)
        print(f"Log in once with this link (it works one time): {link}", flush=True)
    print(f"Seagrass service at {base_url}/ (API docs at {base_url}/api/docs)", flush=True)
    from app.worker_cli import start_embedded_worker, stop_embedded_worker  # H5

    _exit_on_termination()
    worker = start_embedded_worker()
    try:
        uvicorn.run(
            "app.main:create_app",
            factory=True,
            host=args.host,
            port=args.port,
            log_config=UVICORN_LOG_CONFIG,
            access_log=False,  # the request-id middleware logs every request as JSON
        )
    finally:
        stop_embedded_worker(worker)
    return 0


def _exit_on_termination() -> None:
    """Turn SIGTERM into SystemExit, so ``serve`` stops its embedded worker on the way out.

    uvicorn handles SIGTERM and SIGINT while it runs, then restores the handlers it found
    and raises the signal again; with the default SIGTERM handler that killed the process
    before its ``finally`` ran, leaving the worker behind with parent 1.
    """

    def stop(_signum: int, _frame: object) -> None:
        raise SystemExit(0)  # a stop that was asked for, done in order

    signal.signal(signal.SIGTERM, stop)


def _register_serve(subparsers: SubParsers) -> None:
    settings = _settings()
    serve = subparsers.add_parser("serve", help="migrate the database and run the web service")
    serve.add_argument("--host", default=settings.host)
    serve.add_argument("--port", type=int, default=settings.port)
    serve.add_argument(
        "--no-migrate",
        action="store_true",
        help="do not upgrade the database; refuse to start when it is not up to date",
    )
    serve.set_defaults(func=_serve)


def _db(args: argparse.Namespace) -> int:
    from app import migrate

    url = _settings().database_url
    if args.db_command == "upgrade":
        migrate.upgrade(url, args.revision)
    elif args.db_command == "downgrade":
        migrate.downgrade(url, args.revision)
    current = migrate.current_revision(url)
    head = migrate.head_revision()
    state = "up to date" if current == head else f"head is {head}"
    print(f"database revision: {current or '(empty)'} ({state})")
    return 0


def _register_db(subparsers: SubParsers) -> None:
    db = subparsers.add_parser("db", help="database migrations (Alembic)")
    db_sub = db.add_subparsers(
        title="db commands", metavar="DB_COMMAND", dest="db_command", required=True
    )
    upgrade = db_sub.add_parser("upgrade", help="migrate to the latest (or a given) revision")
    upgrade.add_argument("revision", nargs="?", default="head")
    db_sub.add_parser("current", help="show the database's revision")
    downgrade = db_sub.add_parser("downgrade", help="migrate back to a revision ('base' = empty)")
    downgrade.add_argument("revision")
    db.set_defaults(func=_db)


def _create_user(args: argparse.Namespace) -> int:
    from app import migrate
    from app.auth import service
    from app.db import create_db_engine, make_sessionmaker

    if args.password_stdin:
        password: str | None = sys.stdin.readline().rstrip("\r\n")
    elif args.password is not None:
        password = args.password
    elif sys.stdin.isatty():
        password = getpass.getpass("Password: ")
    else:
        password = None
    url = _settings().database_url
    migrate.upgrade(url)
    engine = create_db_engine(url)
    try:
        with make_sessionmaker(engine)() as session:
            try:
                user = service.create_user(session, args.email, password, is_admin=args.admin)
            except service.AuthError as exc:
                raise SeagrassError(str(exc)) from None
            session.commit()
            print(f"created user {user.id} {user.email}{' (site admin)' if user.is_admin else ''}")
    finally:
        engine.dispose()
    return 0


def _register_create_user(subparsers: SubParsers) -> None:
    parser = subparsers.add_parser("create-user", help="create a user account")
    parser.add_argument("--email", required=True)
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--password", help="visible in the process list; prefer --password-stdin")
    group.add_argument("--password-stdin", action="store_true", help="read the password from stdin")
    parser.add_argument("--admin", action="store_true", help="make the user a site admin")
    parser.set_defaults(func=_create_user)


def _register_service_modules(subparsers: SubParsers) -> None:
    for name in SERVICE_COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name is not None and name.startswith(exc.name):
                continue
            raise
        module.register(subparsers)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="seagrass", description="Seagrass survey annotation, training and review service"
    )
    subparsers = parser.add_subparsers(title="commands", metavar="COMMAND")
    _register_serve(subparsers)
    _register_db(subparsers)
    _register_create_user(subparsers)
    _register_service_modules(subparsers)
    register_modules(subparsers, ML_COMMAND_MODULES)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    return run_parsed(build_parser(), argv)
