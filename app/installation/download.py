"""Resumable HTTP download into a partial file, checked against a SHA-256 digest."""

from __future__ import annotations

import hashlib
import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path

from ml.errors import SeagrassError

CHUNK = 1 << 20
TIMEOUT_S = 30.0

# Called with (bytes so far, total bytes or None) as the file arrives.
Progress = Callable[[int, int | None], None]


class DownloadError(SeagrassError):
    """A file could not be downloaded, or what arrived is not the expected file."""


def _sha256_of(path: Path) -> hashlib._Hash:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(CHUNK), b""):
            digest.update(block)
    return digest


def download(
    url: str, partial: Path, expected_sha256: str, progress: Progress | None = None
) -> str:
    """Download ``url`` into ``partial``, resuming what an earlier try left there.

    Returns the file's SHA-256. ``expected_sha256`` may be a prefix of the digest (as
    torchvision publishes it). A file whose digest does not match is deleted, so the
    next try starts afresh, and DownloadError says so.
    """
    partial.parent.mkdir(parents=True, exist_ok=True)
    have = partial.stat().st_size if partial.exists() else 0
    request = urllib.request.Request(url, headers={"Range": f"bytes={have}-"} if have else {})
    try:
        response = urllib.request.urlopen(request, timeout=TIMEOUT_S)
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and have:  # the partial file is already whole
            return _finish(partial, expected_sha256, url)
        raise DownloadError(f"cannot download {url}: HTTP {exc.code} {exc.reason}") from exc
    except (urllib.error.URLError, OSError) as exc:
        reason = getattr(exc, "reason", exc)
        raise DownloadError(f"cannot download {url}: {reason}") from exc
    with response:
        resumed = have > 0 and response.status == 206
        if not resumed:
            have = 0  # the server sent the whole file: start over
        length = response.headers.get("Content-Length")
        total = have + int(length) if length and length.isdigit() else None
        try:
            with open(partial, "ab" if resumed else "wb") as out:
                while block := response.read(CHUNK):
                    out.write(block)
                    have += len(block)
                    if progress is not None:
                        progress(have, total)
        except OSError as exc:  # a dropped connection keeps what arrived, for a resume
            raise DownloadError(
                f"download of {url} stopped after {have:,} bytes ({exc}); run it again to resume"
            ) from exc
    if total is not None and have < total:
        raise DownloadError(
            f"download of {url} stopped after {have:,} of {total:,} bytes; run it again to resume"
        )
    return _finish(partial, expected_sha256, url)


def _finish(partial: Path, expected_sha256: str, url: str) -> str:
    digest = _sha256_of(partial).hexdigest()
    if not digest.startswith(expected_sha256.lower()):
        partial.unlink(missing_ok=True)
        raise DownloadError(
            f"the file from {url} has SHA-256 {digest}, expected {expected_sha256}; it was "
            "deleted (a wrong mirror or a corrupted transfer)"
        )
    return digest
