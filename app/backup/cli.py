"""``seagrass backup --to TARGET`` and ``seagrass restore --from TARGET``.

TARGET is a folder or ``s3://bucket/prefix`` (S3 endpoint and credentials as for the
file store: the ``SEAGRASS_S3_*`` settings, else boto3's own lookup).
"""

from __future__ import annotations

import argparse

from app.backup import service
from app.backup.target import BackupError, open_target
from app.config import Settings, get_settings
from app.db import create_db_engine, make_sessionmaker
from app.flows.after_restore import SettledJobs, settle_jobs_after_restore
from app.models import load_all_models
from app.queue import get_queue_client


def _say(message: str) -> None:
    print(message, flush=True)


def _backup(args: argparse.Namespace) -> int:
    settings = get_settings()
    target = open_target(args.to, settings)
    manifest = service.take_backup(settings, target, _say)
    size = sum(f.size for f in manifest.files)
    print(
        f"Backed up snapshot {manifest.id} to {target.description}: {len(manifest.files)} "
        f"files ({size:,} bytes), {sum(manifest.counts.values())} database rows; "
        f"{manifest.copied_objects} new files copied, {manifest.reused_objects} already "
        f"there; {manifest.seconds:.1f} s."
    )
    if manifest.missing:
        print(
            f"Note: {len(manifest.missing)} old job artefacts (exports, pseudo-labels) "
            "were no longer in the file store and are not in the backup."
        )
    return 0


def _restore(args: argparse.Namespace) -> int:
    settings = get_settings()
    target = open_target(args.source, settings)
    if args.list:
        for snapshot_id in target.snapshot_ids():
            manifest = target.read_manifest(snapshot_id)
            print(
                f"{manifest.id}  revision {manifest.revision}  {manifest.database.dialect}  "
                f"{len(manifest.files)} files"
            )
        return 0
    if args.verify_only:
        manifest = target.read_manifest(args.snapshot)
        problems = service.verify_snapshot(target, manifest)
        for problem in problems:
            print(f"  {problem}")
        if problems:
            raise BackupError(f"snapshot {manifest.id} has {len(problems)} damaged objects")
        objects = len(manifest.every_object())
        print(f"Snapshot {manifest.id}: every checksum matches ({objects} objects).")
        return 0
    manifest = service.restore(settings, target, args.snapshot, _say)
    print(
        f"Restored snapshot {manifest.id} from {target.description}: {len(manifest.files)} "
        f"files and {sum(manifest.counts.values())} database rows, every checksum verified. "
        "Start the service with `seagrass serve`."
    )
    settled = settle_restored_jobs(settings)
    if settled.describe():
        print(settled.describe())
    return 0


def settle_restored_jobs(settings: Settings) -> SettledJobs:
    """The restored jobs that were queued or running (``app.flows.after_restore``)."""
    load_all_models()
    engine = create_db_engine(settings.database_url)
    try:
        with make_sessionmaker(engine)() as session:
            return settle_jobs_after_restore(session, get_queue_client(settings))
    finally:
        engine.dispose()


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    backup = subparsers.add_parser(
        "backup",
        help="write a consistent snapshot of this installation (database, files, models)",
        description=(
            "Snapshot the database, then copy the files it refers to, into a folder or "
            "an S3 prefix. Later backups into the same place copy only new files. The "
            "service may keep running (uploads and reviews go on)."
        ),
    )
    backup.add_argument(
        "--to", required=True, metavar="TARGET", help="a folder or s3://bucket/prefix"
    )
    backup.set_defaults(func=_backup)
    restore = subparsers.add_parser(
        "restore",
        help="rebuild an empty installation from a backup, verifying every checksum",
        description=(
            "Restore into the (empty) database, file store and data folder the settings "
            "name, then migrate the database to this version."
        ),
    )
    restore.add_argument("--from", dest="source", required=True, metavar="TARGET")
    restore.add_argument("--snapshot", default=None, help="a snapshot id (default: the newest)")
    what = restore.add_mutually_exclusive_group()
    what.add_argument("--list", action="store_true", help="list the snapshots and stop")
    what.add_argument(
        "--verify-only", action="store_true", help="check every checksum; restore nothing"
    )
    restore.set_defaults(func=_restore)
