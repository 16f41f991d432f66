"""Import a DeepSeagrass-style tree (``ROOT/<Class>/*.jpg``) from a folder or a zip.

The files go through the images domain's own upload pipeline (``UploadProcessor``:
sniffing, size and pixel limits, dedup by content hash, full decode, metadata CSV),
fed a multipart stream made on the fly from the members, so import and upload can
never disagree about what an acceptable image is. Then each imported image gets the
label of its nearest class folder through the labels service, which writes the audit
trail. A ``metadata.csv`` at the top of the tree is applied like an upload's.
"""

from __future__ import annotations

import secrets
import zipfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Literal

from sqlalchemy.orm import Session

from app.auth.models import User
from app.imagebudget import ImageMemoryBudget
from app.images.models import Image
from app.images.schemas import MetadataReport
from app.images.upload import UploadLimits, UploadProcessor
from app.imports.archive import (
    ArchiveError,
    Member,
    Skipped,
    folder_members,
    label_from_folders,
    open_zip,
    read_member,
    zip_members,
)
from app.labels import service as labels_service
from app.labels.models import ImageLabel
from app.multipart import BodyRefused
from app.projects.models import Project
from app.storage import Storage

METADATA_NAME = "metadata.csv"
MAX_METADATA_BYTES = 10 * 1024 * 1024

FileStatus = Literal["stored", "duplicate", "rejected"]


@dataclass
class ImportedFile:
    path: str
    status: FileStatus
    image_id: int | None = None
    label: str | None = None
    reason: str | None = None


@dataclass
class ImportReport:
    files: list[ImportedFile] = field(default_factory=list)
    metadata: MetadataReport | None = None

    def count(self, status: str) -> int:
        return sum(1 for f in self.files if f.status == status)

    @property
    def labelled(self) -> int:
        return sum(1 for f in self.files if f.label is not None and f.status != "rejected")

    def summary(self) -> str:
        return (
            f"{self.count('stored')} stored, {self.count('duplicate')} duplicate, "
            f"{self.count('rejected')} rejected, {self.labelled} labelled from folder names"
        )


def _header_filename(path: str) -> bytes:
    # The basename (the upload pipeline keeps only that), safe inside a quoted header.
    name = path.rsplit("/", 1)[-1].replace('"', "'")
    return name.encode("utf-8")


def _multipart(
    archive: zipfile.ZipFile | None,
    members: Sequence[Member],
    metadata: Member | None,
    boundary: bytes,
    refused: Callable[[], bool],
) -> Iterator[bytes]:
    """A multipart/form-data body with one ``files`` part per member, streamed; the
    rest of a member is left out once ``refused()`` (the pipeline refused it)."""
    if metadata is not None:
        yield b"--" + boundary + b'\r\nContent-Disposition: form-data; name="metadata"; '
        yield b'filename="metadata.csv"\r\nContent-Type: text/csv\r\n\r\n'
        yield from read_member(archive, metadata)
        yield b"\r\n"
    for member in members:
        yield (
            b"--" + boundary + b'\r\nContent-Disposition: form-data; name="files"; filename="'
            + _header_filename(member.path)
            + b'"\r\nContent-Type: application/octet-stream\r\n\r\n'
        )  # fmt: skip
        yield from read_member(archive, member, refused)
        yield b"\r\n"
    yield b"--" + boundary + b"--\r\n"


def _without_metadata(skipped: Sequence[Skipped]) -> list[Skipped]:
    # The metadata CSV is not an image, but it is not refused either.
    return [s for s in skipped if s.path.casefold() != METADATA_NAME]


def _metadata_member(archive: zipfile.ZipFile | None, root: Path | None) -> Member | None:
    """A top-level metadata.csv (any case), within the size limit."""
    if archive is not None:
        for info in archive.infolist():
            if info.filename.casefold() == METADATA_NAME and not info.is_dir():
                if info.file_size > MAX_METADATA_BYTES:
                    raise ArchiveError(f"{METADATA_NAME} exceeds {MAX_METADATA_BYTES:,} bytes", 413)
                return Member(path=info.filename, size=info.file_size, info=info)
        return None
    if root is not None:
        for path in root.iterdir():
            if path.name.casefold() == METADATA_NAME and path.is_file():
                size = path.stat().st_size
                if size > MAX_METADATA_BYTES:
                    raise ArchiveError(f"{METADATA_NAME} exceeds {MAX_METADATA_BYTES:,} bytes", 413)
                return Member(path=path.name, size=size, source=path)
    return None


def import_members(
    session: Session,
    storage: Storage,
    project: Project,
    user: User,
    members: Sequence[Member],
    skipped: Sequence[Skipped],
    *,
    archive: zipfile.ZipFile | None,
    metadata: Member | None,
    limits: UploadLimits,
    overwrite_labels: bool = False,
    budget: ImageMemoryBudget | None = None,
) -> ImportReport:
    """Store ``members`` as images of ``project`` and label them from their folders.

    An image that already has a different label keeps it unless ``overwrite_labels``;
    the file's entry then says so in ``reason``. Decoding a member to check it takes
    image memory from ``budget`` as an upload's does (None: a tool running alone).
    """
    boundary = b"seagrass-import-" + secrets.token_hex(16).encode()
    # Sizes were checked member by member; the request cap only has to fit them all.
    declared = sum(m.size for m in members) + (metadata.size if metadata else 0)
    processor = UploadProcessor(
        session=session,
        storage=storage,
        project=project,
        user=user,
        limits=UploadLimits(
            max_file_bytes=limits.max_file_bytes,
            max_request_bytes=declared + 1024 * (len(members) + 2),
            max_pixels=limits.max_pixels,
        ),
        boundary=boundary,
        budget=budget,
    )
    try:
        result = processor.run(
            _multipart(archive, members, metadata, boundary, processor.file_refused)
        )
    except BodyRefused as exc:
        raise ArchiveError(exc.detail, exc.status) from None
    except zipfile.BadZipFile as exc:
        # A member whose bytes do not match its header (CRC or size): stop there.
        session.rollback()
        kept = sum(1 for o in processor.outcomes if o.status == "stored")
        raise ArchiveError(
            f"corrupt zip archive: {exc}; the {kept} images stored before it are kept", 400
        ) from None
    classes = project.class_names
    report = ImportReport(metadata=result.metadata)
    for outcome in result.files:
        member = members[outcome.index]
        label = label_from_folders(member.parts, classes)
        entry = ImportedFile(
            path=member.path,
            status=outcome.status,
            image_id=outcome.image_id,
            reason=outcome.reason,
        )
        if label is not None and outcome.image_id is not None:
            entry.label = classes[label]
            note = _apply_label(session, project, user, outcome.image_id, label, overwrite_labels)
            if note is not None:
                entry.reason = note if entry.reason is None else f"{entry.reason}; {note}"
        report.files.append(entry)
    session.commit()
    report.files.extend(
        ImportedFile(path=s.path, status="rejected", reason=s.reason) for s in skipped
    )
    return report


def _apply_label(
    session: Session, project: Project, user: User, image_id: int, label: int, overwrite: bool
) -> str | None:
    current = session.query(ImageLabel).filter(ImageLabel.image_id == image_id).one_or_none()
    if current is not None and current.label == label:
        return None
    if current is not None and not overwrite:
        return (
            f"kept its label {project.class_names[current.label]} "
            f"(folder says {project.class_names[label]})"
        )
    image = session.get(Image, image_id)
    assert image is not None
    labels_service.set_image_label(session, project, image, label, user)
    return None


def import_folder(
    session: Session,
    storage: Storage,
    project: Project,
    user: User,
    root: Path,
    *,
    limits: UploadLimits,
    overwrite_labels: bool = False,
    budget: ImageMemoryBudget | None = None,
) -> ImportReport:
    members, skipped = folder_members(root)
    return import_members(
        session, storage, project, user, members, _without_metadata(skipped),
        archive=None, metadata=_metadata_member(None, root), limits=limits,
        overwrite_labels=overwrite_labels, budget=budget,
    )  # fmt: skip


def import_zip(
    session: Session,
    storage: Storage,
    project: Project,
    user: User,
    stream: BinaryIO,
    *,
    limits: UploadLimits,
    max_total_bytes: int,
    overwrite_labels: bool = False,
    budget: ImageMemoryBudget | None = None,
) -> ImportReport:
    """Import a zip archive (seekable stream); ArchiveError for the archive as a whole."""
    with open_zip(stream) as archive:
        members, skipped = zip_members(
            archive, max_file_bytes=limits.max_file_bytes, max_total_bytes=max_total_bytes
        )
        if not members:
            raise ArchiveError("the archive holds no image files", 422)
        return import_members(
            session, storage, project, user, members, _without_metadata(skipped),
            archive=archive, metadata=_metadata_member(archive, None), limits=limits,
            overwrite_labels=overwrite_labels, budget=budget,
        )  # fmt: skip
