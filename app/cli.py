"""The ``seagrass`` console script: service commands plus the ml library's commands.

Service command groups live beside their domain; each module exposes
``register(subparsers)`` like the ml CLI modules do. Import yours here and add it to
``SERVICE_COMMANDS``.
"""

from __future__ import annotations

import argparse
import getpass
import os
import signal
import sys
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

from app import worker_cli
from app.auth import service as auth_service
from app.backup import cli as backup_cli
from app.config import Settings, get_settings
from app.db import create_db_engine, make_sessionmaker
from app.imports import cli as import_cli
from app.installation import cli as weights_cli
from ml.cli import COMMAND_MODULES as ML_COMMAND_MODULES
from ml.cli import register_modules, run_parsed
from ml.errors import SeagrassError

if TYPE_CHECKING:
    SubParsers = argparse._SubParsersAction[argparse.ArgumentParser]

# seagrass import, seagrass worker, seagrass weights, seagrass backup / restore.
SERVICE_COMMANDS: tuple[Callable[[SubParsers], None], ...] = (
    import_cli.register,
    worker_cli.register,
    weights_cli.register,
    backup_cli.register,
)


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


# Seconds a (re)started API process has to answer uvicorn's supervisor.
API_PROCESS_START_S = 60


def _first_start_admin(database_url: str, base_url: str) -> str | None:
    """On an empty database: create an admin and return a one-time login link."""
    settings = get_settings()
    engine = create_db_engine(database_url)
    try:
        with make_sessionmaker(engine)() as session:
            if auth_service.count_users(session) > 0:
                return None
            user = auth_service.create_user(
                session, "admin@localhost", None, is_admin=True, display_name="admin"
            )
            plain = auth_service.create_login_link(session, user, settings.login_link_minutes)
            session.commit()
    finally:
        engine.dispose()
    return auth_service.login_link_url(base_url, plain)


def _announce(settings: Settings, base_url: str) -> None:
    """Print where the service is, and warn when its links would open only here."""
    print(f"Seagrass service at {base_url}/ (API docs at {base_url}/api/docs)", flush=True)
    warning = settings.model_copy(update={"public_url": base_url}).local_links_warning()
    if warning:
        print(f"warning: {warning}.", file=sys.stderr, flush=True)


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    from app import migrate

    settings = get_settings()
    if args.workers < 1:
        print(f"error: --workers must be at least 1, got {args.workers}", file=sys.stderr)
        return 2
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
    _announce(settings, base_url)
    # The app (made by uvicorn's factory call) builds its links from these.
    os.environ["SEAGRASS_HOST"], os.environ["SEAGRASS_PORT"] = args.host, str(args.port)
    get_settings.cache_clear()
    _exit_on_termination()
    worker = worker_cli.start_embedded_worker()
    try:
        uvicorn.run(
            "app.main:create_app",
            factory=True,
            host=args.host,
            port=args.port,
            log_config=UVICORN_LOG_CONFIG,
            access_log=False,  # the request-id middleware logs every request as JSON
            # The app reads forwarded headers itself, from SEAGRASS_TRUSTED_PROXIES only.
            proxy_headers=False,
            workers=args.workers,
            # A new API process imports torch before it first answers the supervisor's
            # ping; on a busy machine that takes longer than uvicorn's 5 s.
            timeout_worker_healthcheck=API_PROCESS_START_S,
        )
    finally:
        worker_cli.stop_embedded_worker(worker)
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
    settings = get_settings()
    serve = subparsers.add_parser("serve", help="migrate the database and run the web service")
    serve.add_argument("--host", default=settings.host)
    serve.add_argument("--port", type=int, default=settings.port)
    serve.add_argument(
        "--workers",
        type=int,
        default=settings.api_processes,
        help="API processes on the one port (default SEAGRASS_API_PROCESSES, 1); "
        "each has its own database pool",
    )
    serve.add_argument(
        "--no-migrate",
        action="store_true",
        help="do not upgrade the database; refuse to start when it is not up to date",
    )
    serve.set_defaults(func=_serve)


def _db(args: argparse.Namespace) -> int:
    from app import migrate

    url = get_settings().database_url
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

    if args.password_stdin:
        password: str | None = sys.stdin.readline().rstrip("\r\n")
    elif args.password is not None:
        password = args.password
    elif sys.stdin.isatty():
        password = getpass.getpass("Password: ")
    else:
        password = None
    url = get_settings().database_url
    migrate.upgrade(url)
    engine = create_db_engine(url)
    try:
        with make_sessionmaker(engine)() as session:
            try:
                user = auth_service.create_user(
                    session,
                    args.email,
                    password,
                    is_admin=args.admin,
                    may_create_projects=args.may_create_projects,
                )
            except auth_service.AuthError as exc:
                raise SeagrassError(str(exc)) from None
            session.commit()
            role = (
                " (site admin)"
                if user.is_admin
                else " (may create projects)"
                if user.may_create_projects
                else ""
            )
            print(f"created user {user.id} {user.email}{role}")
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
    parser.add_argument(
        "--may-create-projects",
        action="store_true",
        help="let the user create projects (site admins always may)",
    )
    parser.set_defaults(func=_create_user)


def _login_link(args: argparse.Namespace) -> int:
    settings = get_settings()
    engine = create_db_engine(settings.database_url)
    try:
        with make_sessionmaker(engine)() as session:
            user = auth_service.get_user_by_email(session, args.email)
            if user is None:
                raise SeagrassError(f"no user with email {args.email}")
            plain = auth_service.create_login_link(session, user, settings.login_link_minutes)
            session.commit()
    finally:
        engine.dispose()
    print(auth_service.login_link_url(settings.base_url(), plain))
    return 0


def _register_login_link(subparsers: SubParsers) -> None:
    parser = subparsers.add_parser(
        "login-link",
        help="print a one-time sign-in link for a user (e.g. a locked-out admin)",
    )
    parser.add_argument("--email", required=True)
    parser.set_defaults(func=_login_link)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="seagrass", description="Seagrass survey annotation, training and review service"
    )
    subparsers = parser.add_subparsers(title="commands", metavar="COMMAND")
    _register_serve(subparsers)
    _register_db(subparsers)
    _register_create_user(subparsers)
    _register_login_link(subparsers)
    for register in SERVICE_COMMANDS:
        register(subparsers)
    register_modules(subparsers, ML_COMMAND_MODULES)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    return run_parsed(build_parser(), argv)
