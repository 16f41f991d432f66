"""File and folder names as sent by a client, made safe to store and show."""

from __future__ import annotations


def sanitise_filename(raw: str) -> str:
    """The last path component, without control characters (NUL included) or leading dots."""
    name = raw.replace("\\", "/").rsplit("/", 1)[-1]
    name = "".join(ch for ch in name if ch.isprintable()).strip().lstrip(".").strip()
    if not name:
        return "unnamed"
    if len(name) > 255:
        stem, dot, suffix = name.rpartition(".")
        name = (stem[: 250 - len(suffix)] + dot + suffix) if dot and len(suffix) < 10 else name
        name = name[:255]
    return name


def sanitise_folder(raw: str) -> str | None:
    """The folder part of a sent path ("survey/site-a/img.jpg" -> "survey/site-a"), without
    empty, "." or ".." components or control characters; None when there is none. The
    start is cut when long: the folders nearest the file tell same-named files apart."""
    parts = raw.replace("\\", "/").split("/")[:-1]
    kept = ["".join(ch for ch in p if ch.isprintable()).strip() for p in parts]
    folder = "/".join(p for p in kept if p and p not in (".", ".."))
    return folder[-255:].lstrip("/") or None
