"""``seagrass import --project P DIR``: bring in a DeepSeagrass-style folder tree."""

from __future__ import annotations

import argparse
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session

from app.auth import service as auth_service
from app.auth.models import User
from app.config import get_settings
from app.db import engine_from_settings, make_sessionmaker
from app.flows.after_import import after_import
from app.images.metadata import METADATA_COLUMNS
from app.images.upload import UploadLimits
from app.imports import service
from app.projects.models import Project
from app.storage import get_storage
from ml.errors import SeagrassError


def find_project(session: Session, ref: str) -> Project:
    """A project by id or by (unique, case-insensitive) name."""
    if ref.isdigit():
        project = session.get(Project, int(ref))
        if project is not None:
            return project
    matches = [p for p in session.scalars(select(Project)) if p.name.casefold() == ref.casefold()]
    if len(matches) == 1:
        return matches[0]
    if len(matches) > 1:
        ids = ", ".join(str(p.id) for p in matches)
        raise SeagrassError(f"several projects are named {ref!r} (ids {ids}); pass the id")
    raise SeagrassError(f"no project with id or name {ref!r}")


def find_user(session: Session, email: str | None) -> User:
    """The named user, or else the first site administrator (labels are recorded as theirs)."""
    if email:
        user = auth_service.get_user_by_email(session, email)
        if user is None:
            raise SeagrassError(f"no user with email {email}")
        return user
    admin = session.scalar(select(User).where(User.is_admin.is_(True)).order_by(User.id))
    if admin is None:
        raise SeagrassError("no administrator exists yet: run `seagrass create-user` first")
    return admin


def _run(args: argparse.Namespace) -> int:
    root = Path(args.directory)
    if not root.is_dir():
        raise SeagrassError(f"{root}: not a folder")
    settings = get_settings()
    engine = engine_from_settings(settings)
    try:
        with make_sessionmaker(engine)() as session:
            project = find_project(session, args.project)
            user = find_user(session, args.user)
            limits = UploadLimits.from_settings(settings)
            report = service.import_folder(
                session, get_storage(settings), project, user, root,
                limits=limits, overwrite_labels=args.overwrite_labels,
            )  # fmt: skip
            after_import(session, project, user, report, settings)
    finally:
        engine.dispose()
    for entry in report.files:
        if entry.status == "rejected" or (entry.reason and args.verbose):
            print(f"{entry.status:9} {entry.path}: {entry.reason}")
        elif args.verbose:
            print(f"{entry.status:9} {entry.path} -> image {entry.image_id} ({entry.label or '-'})")
    if report.metadata is not None:
        meta = report.metadata
        print(f"metadata.csv: {meta.matched} of {meta.rows} rows matched")
        for problem in meta.problems:
            print(f"  line {problem.line}: {problem.problem}")
    print(f"{project.name} (project {project.id}): {report.summary()}")
    return 0


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "import",
        help="import a folder tree of images (ROOT/<Class>/*.jpg: folder = image label)",
        description="Import every image under DIR into a project. The nearest enclosing "
        "folder named like a project class gives the image label (Train/Strappy/x.jpg -> "
        f"Strappy); a top-level metadata.csv ({', '.join(METADATA_COLUMNS)}) is applied "
        "as on upload. Files already in the project count as "
        "duplicates.",
    )
    parser.add_argument("directory", metavar="DIR")
    parser.add_argument("--project", required=True, help="project id or name")
    parser.add_argument("--user", default=None, help="record labels as this user (email)")
    parser.add_argument(
        "--overwrite-labels",
        action="store_true",
        help="replace existing image labels that differ from the folder's class",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="one line per file")
    parser.set_defaults(func=_run)
