"""Safe reading of uploaded zip archives and folder trees, before anything is stored.

Nothing from an archive is ever written to a path named by the archive: files go to
content-addressed storage, and member names are only used as file names and labels.
Names are still checked (``..``, absolute paths, NUL bytes, drive letters), so that no
stored filename or label can carry them. Zip bombs are stopped three ways: the sum
of declared sizes is capped before reading, each member is read with a byte limit
equal to its declared size (and the per-file limit), and zipfile's CRC check catches
members that inflate past what they declare.
"""

from __future__ import annotations

import stat
import zipfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import IO, BinaryIO

from ml.errors import SeagrassError
from ml.imageio import IMAGE_SUFFIXES

MAX_ENTRIES = 100_000
# Archive members that are never survey photos (macOS and Windows litter).
_IGNORED_PARTS = frozenset({"__MACOSX", ".DS_Store", "Thumbs.db", "desktop.ini"})


class ArchiveError(SeagrassError):
    """The archive as a whole cannot be imported; ``status`` is the HTTP status to use."""

    def __init__(self, message: str, status: int = 400) -> None:
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class Member:
    """One file to import: its path inside the archive or folder (posix, relative)."""

    path: str
    size: int
    info: zipfile.ZipInfo | None = None
    source: Path | None = None

    @property
    def parts(self) -> tuple[str, ...]:
        return PurePosixPath(self.path).parts

    @property
    def filename(self) -> str:
        return self.parts[-1]


@dataclass(frozen=True)
class Skipped:
    """A member that will not be imported, and why (one line)."""

    path: str
    reason: str


def unsafe_name_reason(name: str) -> str | None:
    """Why a member name is refused, or None when it is a plain relative path."""
    if "\0" in name:
        return "file name contains a NUL byte"
    if any(ord(ch) < 32 for ch in name):
        return "file name contains control characters"
    normalised = name.replace("\\", "/")
    if normalised.startswith("/") or (len(normalised) > 1 and normalised[1] == ":"):
        return "absolute path in archive"
    if any(part == ".." for part in normalised.split("/")):
        return "path escapes the archive ('..')"
    if len(PurePosixPath(normalised).name.encode()) > 255:
        return "file name is longer than 255 bytes"
    return None


def _is_ignored(parts: Sequence[str]) -> bool:
    return any(part in _IGNORED_PARTS or part.startswith(".") for part in parts)


def _is_image_name(name: str) -> bool:
    return PurePosixPath(name).suffix.lower() in IMAGE_SUFFIXES


def open_zip(stream: BinaryIO) -> zipfile.ZipFile:
    """Open an uploaded archive; a non-zip answers ArchiveError(415)."""
    try:
        return zipfile.ZipFile(stream)
    except zipfile.BadZipFile as exc:
        raise ArchiveError(f"the upload is not a readable zip archive ({exc})", 415) from exc
    except (OSError, ValueError, EOFError) as exc:
        raise ArchiveError(f"the upload is not a readable zip archive ({exc})", 415) from exc


def zip_members(
    archive: zipfile.ZipFile,
    *,
    max_file_bytes: int,
    max_total_bytes: int,
    max_entries: int = MAX_ENTRIES,
) -> tuple[list[Member], list[Skipped]]:
    """The image members worth importing and the ones refused, in archive order.

    Raises ArchiveError(413) when the archive declares more entries or more bytes in
    total than allowed, before anything is decompressed.
    """
    infos = archive.infolist()
    if len(infos) > max_entries:
        raise ArchiveError(
            f"archive has {len(infos):,} entries; at most {max_entries:,} are allowed", 413
        )
    members: list[Member] = []
    skipped: list[Skipped] = []
    total = 0
    for info in infos:
        name = info.filename
        if info.is_dir():
            continue
        reason = unsafe_name_reason(name)
        path = name.replace("\\", "/")
        parts = tuple(p for p in path.split("/") if p not in ("", "."))
        if reason is None and _is_ignored(parts):
            continue
        if reason is None and stat.S_ISLNK(info.external_attr >> 16):
            reason = "symbolic link"
        if reason is None and info.flag_bits & 0x1:
            reason = "encrypted entry"
        if reason is None and not _is_image_name(name):
            reason = f"not an image file name (expected one of {', '.join(sorted(IMAGE_SUFFIXES))})"
        if reason is None and info.file_size > max_file_bytes:
            reason = f"file is larger than the limit of {max_file_bytes:,} bytes"
        if reason is not None:
            skipped.append(Skipped(path=name.replace("\0", "\\0"), reason=reason))
            continue
        total += info.file_size
        if total > max_total_bytes:
            raise ArchiveError(
                f"archive unpacks to more than {max_total_bytes:,} bytes "
                "(declared sizes); split it into smaller archives",
                413,
            )
        members.append(Member(path="/".join(parts), size=info.file_size, info=info))
    return members, skipped


def folder_members(root: Path) -> tuple[list[Member], list[Skipped]]:
    """Image files under ``root`` (sorted, hidden files skipped), and non-images refused.

    Symbolic links are followed only when they stay inside ``root``.
    """
    if not root.is_dir():
        raise ArchiveError(f"{root}: not a folder")
    resolved_root = root.resolve()
    members: list[Member] = []
    skipped: list[Skipped] = []
    for path in sorted(root.rglob("*")):
        relative = path.relative_to(root)
        if _is_ignored(relative.parts) or path.is_dir():
            continue
        rel = relative.as_posix()
        if not path.resolve().is_relative_to(resolved_root):
            skipped.append(Skipped(rel, "symbolic link pointing outside the folder"))
            continue
        if not path.is_file():
            continue
        if not _is_image_name(rel):
            skipped.append(Skipped(rel, "not an image file name"))
            continue
        members.append(Member(path=rel, size=path.stat().st_size, source=path))
    return members, skipped


READ_CHUNK = 256 * 1024


def read_member(
    archive: zipfile.ZipFile | None,
    member: Member,
    refused: Callable[[], bool] = lambda: False,
) -> Iterator[bytes]:
    """The member's bytes in chunks (from the archive or from disk), until ``refused()``
    says the rest is not wanted: a member refused from its first bytes (not an image,
    too many pixels) is not inflated any further."""
    if member.info is not None:
        if archive is None:
            raise ValueError("zip member without its archive")
        opened: IO[bytes] = archive.open(member.info)
    elif member.source is not None:
        opened = member.source.open("rb")
    else:
        raise ValueError("member has neither a zip entry nor a source path")
    with opened as handle:
        while not refused() and (chunk := handle.read(READ_CHUNK)):
            yield chunk


def label_from_folders(parts: Sequence[str], classes: Sequence[str]) -> int | None:
    """The class index named by the nearest enclosing folder (case-insensitive).

    ``Train/Strappy/x.jpg`` gives Strappy, so a DeepSeagrass split folder can be
    imported as is; a file in no class folder gets no label.
    """
    lookup = {name.casefold(): index for index, name in enumerate(classes)}
    for folder in reversed(parts[:-1]):
        index = lookup.get(folder.casefold())
        if index is not None:
            return index
    return None
