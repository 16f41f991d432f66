"""Direct-I/O writes: exact bytes at every size, and a plain write where it is refused."""

from __future__ import annotations

import errno
import fcntl
import hashlib
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from app.config import Settings
from app.storage import LocalStorage, ObjectTooLarge, directio, get_storage
from app.storage.directio import ALIGNMENT, AlignedBuffers, fill, write_file

SIZES = [0, 1, ALIGNMENT - 1, ALIGNMENT, ALIGNMENT + 1, 9 * 1024 * 1024 + 17]


def _write(path: Path, data: bytes, buffers: AlignedBuffers, **kwargs: Any) -> bool:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        with buffers.take(len(data)) as buffer:
            buffer[: directio.BUFFER_STEP] = b"\xee" * directio.BUFFER_STEP  # stale bytes
            size = fill(buffer, [data[:5], memoryview(data)[5:]])
            assert size == len(data)
            return write_file(fd, buffer, size, **kwargs)
    finally:
        os.close(fd)


def _takes_direct_io(folder: Path) -> bool:
    """Whether this folder's filesystem accepts an aligned O_DIRECT write (ext4 and
    xfs do, tmpfs may not): the plain path must give the same bytes either way."""
    if not directio.O_DIRECT:
        return False
    try:
        fd = os.open(folder / "probe", os.O_WRONLY | os.O_CREAT | directio.O_DIRECT, 0o600)
    except OSError:
        return False
    try:
        with AlignedBuffers().take(ALIGNMENT) as buffer:
            os.pwrite(fd, memoryview(buffer)[:ALIGNMENT], 0)
        return True
    except OSError:
        return False
    finally:
        os.close(fd)
        os.unlink(folder / "probe")


@pytest.mark.parametrize("size", SIZES)
def test_every_size_is_written_exactly(tmp_path: Path, size: int) -> None:
    data = os.urandom(size)
    used = _write(tmp_path / "out", data, AlignedBuffers())
    assert (tmp_path / "out").read_bytes() == data
    assert used is (size >= ALIGNMENT and _takes_direct_io(tmp_path))


def test_direct_writes_can_be_turned_off(tmp_path: Path) -> None:
    data = os.urandom(3 * ALIGNMENT)
    assert _write(tmp_path / "out", data, AlignedBuffers(), direct=False) is False
    assert (tmp_path / "out").read_bytes() == data


def test_a_filesystem_that_refuses_the_flag_gets_a_plain_write(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = fcntl.fcntl

    def refuse(fd: int, cmd: int, arg: int = 0) -> int:
        if cmd == fcntl.F_SETFL and arg & directio.O_DIRECT:
            raise OSError(errno.EINVAL, "Invalid argument")
        return real(fd, cmd, arg)

    monkeypatch.setattr(directio.fcntl, "fcntl", refuse)
    data = os.urandom(5 * ALIGNMENT + 3)
    assert _write(tmp_path / "out", data, AlignedBuffers()) is False
    assert (tmp_path / "out").read_bytes() == data


def _on_direct_pwrite(
    monkeypatch: pytest.MonkeyPatch, replace: Callable[[int, Any, int], int | None]
) -> None:
    """Route pwrite calls on a file in O_DIRECT mode through ``replace`` (None: do
    the real write)."""
    if not directio.O_DIRECT:
        pytest.skip("this platform has no O_DIRECT")
    real = os.pwrite

    def pwrite(fd: int, data: Any, offset: int) -> int:
        if fcntl.fcntl(fd, fcntl.F_GETFL) & directio.O_DIRECT:
            written = replace(fd, data, offset)
            if written is not None:
                return written
        return real(fd, data, offset)

    monkeypatch.setattr(directio.os, "pwrite", pwrite)


def test_a_refused_first_direct_write_falls_back_without_losing_bytes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    refused = []

    def refuse(fd: int, data: Any, offset: int) -> int:
        refused.append(offset)
        raise OSError(errno.EINVAL, "Invalid argument")

    _on_direct_pwrite(monkeypatch, refuse)
    data = os.urandom(4 * ALIGNMENT + 100)
    assert _write(tmp_path / "out", data, AlignedBuffers()) is False
    assert refused == [0]
    assert (tmp_path / "out").read_bytes() == data


def test_a_short_direct_write_is_finished_plainly(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    direct_here = _takes_direct_io(tmp_path)
    real = os.pwrite  # captured before the patch, which replaces os.pwrite itself
    shortened = []

    def write_one_block(fd: int, data: Any, offset: int) -> int | None:
        if shortened:
            return None
        shortened.append(offset)
        return real(fd, memoryview(data)[:ALIGNMENT], offset)

    _on_direct_pwrite(monkeypatch, write_one_block)
    data = os.urandom(6 * ALIGNMENT + 5)
    assert _write(tmp_path / "out", data, AlignedBuffers()) is direct_here
    assert shortened == ([0] if direct_here else [])
    assert (tmp_path / "out").read_bytes() == data


def test_a_disk_error_is_raised_not_swallowed(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def full(fd: int, data: Any, offset: int) -> int:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(directio.os, "pwrite", full)
    with pytest.raises(OSError) as excinfo:
        _write(tmp_path / "out", os.urandom(2 * ALIGNMENT), AlignedBuffers())
    assert excinfo.value.errno == errno.ENOSPC


def test_buffers_fit_the_request_are_reused_and_the_pool_is_bounded() -> None:
    step = directio.BUFFER_STEP
    buffers = AlignedBuffers(keep_bytes=3 * step)
    with buffers.take(1) as first, buffers.take(step + 1) as second:
        assert (len(first), len(second)) == (step, 2 * step)
    assert buffers.free_bytes() == 3 * step
    with buffers.take(10) as again:
        assert again is first  # the smallest that fits
    with buffers.take(5 * step) as big:
        assert len(big) == 5 * step
    assert buffers.free_bytes() == 3 * step  # the big one was not kept


def test_put_bytes_stores_what_put_stream_stores(tmp_path: Path) -> None:
    direct = LocalStorage(tmp_path / "direct")
    plain = LocalStorage(tmp_path / "plain", direct_writes=False)
    for size in SIZES:
        data = os.urandom(size)
        stored = direct.put_bytes(data)
        assert stored == plain.put_stream([data[:7], data[7:]])
        assert stored.key == hashlib.sha256(data).hexdigest()
        assert direct.read_bytes(stored.key) == data
        assert os.stat(direct.path_for(stored.key)).st_mode & 0o777 == 0o644
    assert list(direct.temp_dir.iterdir()) == []


def test_a_failed_put_leaves_no_temporary_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    storage = LocalStorage(tmp_path / "files")

    def broken_fsync(fd: int) -> None:
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr("app.storage.local.os.fsync", broken_fsync)
    with pytest.raises(OSError):
        storage.put_bytes(os.urandom(2 * ALIGNMENT))
    assert list(storage.temp_dir.iterdir()) == []
    assert [p for p in storage.root.rglob("*") if p.is_file()] == []


def test_settings_reach_the_store(tmp_path: Path) -> None:
    storage = get_storage(
        Settings(
            storage_dir=tmp_path / "s",
            storage_direct_writes=False,
            storage_fsync_directories=False,
        )
    )
    assert isinstance(storage, LocalStorage)
    assert storage.direct_writes is False
    assert storage.fsync_directories is False


def test_put_checked_stores_only_what_its_check_accepts(tmp_path: Path) -> None:
    storage = LocalStorage(tmp_path / "files")
    pieces = [os.urandom(3000), memoryview(os.urandom(9000))]
    whole = bytes(pieces[0]) + bytes(pieces[1])
    seen: list[bytes] = []

    def accept(view: memoryview) -> int:
        seen.append(bytes(view))
        return len(view)

    stored, checked = storage.put_checked(pieces, accept)
    assert seen == [whole] and checked == len(whole)
    assert storage.read_bytes(stored.key) == whole

    def refuse(view: memoryview) -> None:
        raise ValueError("not an image")

    with pytest.raises(ValueError, match="not an image"):
        storage.put_checked([os.urandom(5000)], refuse)
    assert [p for p in storage.root.rglob("*") if p.is_file()] == [storage.path_for(stored.key)]
    with pytest.raises(ObjectTooLarge):
        storage.put_checked(pieces, accept, max_bytes=len(whole) - 1)
