"""Hostile archives and folder trees are refused member by member, or as a whole."""

from __future__ import annotations

import io
import stat
import zipfile
from pathlib import Path

import pytest

from app.imports.archive import (
    ArchiveError,
    folder_members,
    label_from_folders,
    open_zip,
    read_member,
    unsafe_name_reason,
    zip_members,
)

CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]
MB = 1024 * 1024


def _zip(entries: dict[str, bytes], compression: int = zipfile.ZIP_STORED) -> zipfile.ZipFile:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=compression) as archive:
        for name, data in entries.items():
            archive.writestr(zipfile.ZipInfo(name), data, compress_type=compression)
    buffer.seek(0)
    return zipfile.ZipFile(buffer)


@pytest.mark.parametrize(
    ("name", "fragment"),
    [
        ("../../etc/passwd.jpg", "escapes"),
        ("Ferny/../../x.jpg", "escapes"),
        ("..\\..\\win.jpg", "escapes"),
        ("/abs/x.jpg", "absolute"),
        ("C:/x.jpg", "absolute"),
        ("a\0b.jpg", "NUL"),
        ("a\nb.jpg", "control"),
        ("x" * 300 + ".jpg", "255 bytes"),
    ],
)
def test_unsafe_names(name: str, fragment: str) -> None:
    reason = unsafe_name_reason(name)
    assert reason is not None and fragment in reason


def test_plain_names_are_fine() -> None:
    assert unsafe_name_reason("Train/Strappy/img 001.jpg") is None
    assert unsafe_name_reason("..hidden-but-not-dotdot.jpg") is None


def test_zip_members_skip_litter_and_refuse_hostile_entries() -> None:
    archive = _zip(
        {
            "Strappy/a.jpg": b"a",
            "Ferny/b.png": b"b",
            "__MACOSX/Strappy/._a.jpg": b"x",
            "Strappy/.DS_Store": b"x",
            "../evil.jpg": b"x",
            "notes.txt": b"x",
            "big.jpg": b"x" * 2000,
        }
    )
    members, skipped = zip_members(archive, max_file_bytes=1000, max_total_bytes=10 * MB)
    assert [m.path for m in members] == ["Strappy/a.jpg", "Ferny/b.png"]
    reasons = {s.path: s.reason for s in skipped}
    assert set(reasons) == {"../evil.jpg", "notes.txt", "big.jpg"}
    assert "escapes" in reasons["../evil.jpg"]
    assert "not an image" in reasons["notes.txt"]
    assert "larger than the limit" in reasons["big.jpg"]
    assert b"".join(read_member(archive, members[0])) == b"a"


def test_symlink_entries_are_refused() -> None:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        info = zipfile.ZipInfo("Strappy/link.jpg")
        info.external_attr = (stat.S_IFLNK | 0o777) << 16
        archive.writestr(info, "/etc/passwd")
    buffer.seek(0)
    members, skipped = zip_members(zipfile.ZipFile(buffer), max_file_bytes=MB, max_total_bytes=MB)
    assert members == [] and skipped[0].reason == "symbolic link"


def test_zip_bomb_by_declared_total_is_refused_before_reading() -> None:
    # 20 entries of 1 MiB zeros compress to ~1 KiB each.
    entries = {f"Strappy/{i}.jpg": b"\0" * MB for i in range(20)}
    archive = _zip(entries, zipfile.ZIP_DEFLATED)
    with pytest.raises(ArchiveError) as excinfo:
        zip_members(archive, max_file_bytes=2 * MB, max_total_bytes=10 * MB)
    assert excinfo.value.status == 413
    assert "more than" in str(excinfo.value)


def test_too_many_entries() -> None:
    archive = _zip({f"{i}.jpg": b"" for i in range(11)})
    with pytest.raises(ArchiveError, match="at most 10"):
        zip_members(archive, max_file_bytes=MB, max_total_bytes=MB, max_entries=10)


def test_member_lying_about_its_size_fails_its_crc() -> None:
    # Rewrite the declared size in both headers to 10 bytes for 1 MiB of content.
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("Strappy/liar.jpg", b"\0" * MB)
    raw = bytearray(buffer.getvalue())
    size = MB.to_bytes(4, "little")
    small = (10).to_bytes(4, "little")
    count = 0
    start = 0
    while (index := raw.find(size, start)) != -1:
        raw[index : index + 4] = small
        count += 1
        start = index + 4
    assert count == 2  # local header and central directory
    archive = zipfile.ZipFile(io.BytesIO(bytes(raw)))
    members, _ = zip_members(archive, max_file_bytes=MB, max_total_bytes=MB)
    assert members[0].size == 10
    with pytest.raises(zipfile.BadZipFile):
        b"".join(read_member(archive, members[0]))


@pytest.mark.parametrize("data", [b"", b"not a zip at all", b"PK\x03\x04garbage"])
def test_non_zip_is_415(data: bytes) -> None:
    with pytest.raises(ArchiveError) as excinfo:
        open_zip(io.BytesIO(data))
    assert excinfo.value.status == 415
    assert "not a readable zip" in str(excinfo.value)


def test_folder_members(tmp_path: Path) -> None:
    (tmp_path / "Train" / "Ferny").mkdir(parents=True)
    (tmp_path / "Train" / "Ferny" / "a.jpg").write_bytes(b"a")
    (tmp_path / "Train" / "Ferny" / ".hidden.jpg").write_bytes(b"h")
    (tmp_path / "loose.png").write_bytes(b"l")
    (tmp_path / "readme.md").write_text("x")
    outside = tmp_path.parent / f"{tmp_path.name}-outside.jpg"
    outside.write_bytes(b"o")
    (tmp_path / "escape.jpg").symlink_to(outside)
    members, skipped = folder_members(tmp_path)
    assert [m.path for m in members] == ["Train/Ferny/a.jpg", "loose.png"]
    assert {s.path: s.reason for s in skipped} == {
        "escape.jpg": "symbolic link pointing outside the folder",
        "readme.md": "not an image file name",
    }
    assert b"".join(read_member(None, members[0])) == b"a"
    with pytest.raises(ArchiveError, match="not a folder"):
        folder_members(tmp_path / "missing")


def test_label_from_nearest_class_folder() -> None:
    assert label_from_folders(("Train", "Strappy", "x.jpg"), CLASSES) == 3
    assert label_from_folders(("ferny", "x.jpg"), CLASSES) == 1
    assert label_from_folders(("Rounded", "sub", "x.jpg"), CLASSES) == 2
    assert label_from_folders(("Strappy", "Ferny", "x.jpg"), CLASSES) == 1
    assert label_from_folders(("x.jpg",), CLASSES) is None
    assert label_from_folders(("Unknown", "x.jpg"), CLASSES) is None
    # The file's own name is never a label.
    assert label_from_folders(("Ferny",), CLASSES) is None
