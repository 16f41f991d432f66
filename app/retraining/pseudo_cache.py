"""CLIP pseudo-labels computed once per image and labelling setup, then reused.

The key is (image sha256, ``labelling_fingerprint(prompts, clip, rows, cols)``): the
pixels and everything else the CLIP verdict depends on. What is cached is each cell's
winning prompt group and group probabilities; the cell label is decided again from
them on every use, so a changed image label needs no CLIP pass either.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from app.retraining.models import PseudoLabelCache

# Rows looked up per query (keeps IN lists short on both databases).
_CHUNK = 500


def _lookup(session: Session, shas: Sequence[str], fingerprint: str) -> dict[str, list[Any]]:
    found: dict[str, list[Any]] = {}
    unique = sorted(set(shas))
    for start in range(0, len(unique), _CHUNK):
        for row in session.scalars(
            select(PseudoLabelCache).where(
                PseudoLabelCache.fingerprint == fingerprint,
                PseudoLabelCache.sha256.in_(unique[start : start + _CHUNK]),
            )
        ):
            found[row.sha256] = list(row.cells)
    return found


def _store(
    factory: sessionmaker[Session], fingerprint: str, computed: dict[str, list[Any]]
) -> None:
    with factory() as session:
        for sha, cells in computed.items():
            session.add(PseudoLabelCache(sha256=sha, fingerprint=fingerprint, cells=cells))
            try:
                session.commit()
            except IntegrityError:  # another job cached the same image meanwhile
                session.rollback()


def cached_pseudo_labels(
    factory: sessionmaker[Session],
    root: Path,
    images: Sequence[tuple[str, str, str]],
    *,
    clip: Any,
    prompts: Any,
    rows: int,
    cols: int,
    classes: Sequence[str],
    batch_size: int = 64,
    progress: Any = None,
) -> tuple[list[Any], dict[str, int]]:
    """Pseudo-labels of ``images`` = [(key under ``root``, sha256, class name)], with
    CLIP run only on images not cached for this setup. Returns the
    ``CellPseudoLabel`` list (in ``images`` order) and {"cached", "computed"} counts."""
    from ml.clip.pseudo_label import (
        CellPseudoLabel,
        decide_label,
        labelling_fingerprint,
        pseudo_label,
    )
    from ml.datasets import ImageRecord
    from ml.labels import image_key

    fingerprint = labelling_fingerprint(prompts, clip, rows, cols)
    with factory() as session:
        cached = _lookup(session, [sha for _, sha, _ in images], fingerprint)
    todo = [(key, sha, label) for key, sha, label in images if sha not in cached]
    computed: dict[str, list[Any]] = {}
    if todo:
        # One CLIP pass per distinct content, even when an image was uploaded twice.
        first: dict[str, tuple[str, str]] = {}
        for key, sha, label in todo:
            first.setdefault(sha, (key, label))
        records = [ImageRecord(path=root / key, label=label) for key, label in first.values()]
        fresh = pseudo_label(
            records,
            clip=clip,
            prompts=prompts,
            rows=rows,
            cols=cols,
            classes=classes,
            root=root,
            batch_size=batch_size,
            progress=progress,
        )
        # Keys as ``pseudo_label`` writes them (a symlinked file may come out as its name).
        sha_of_key = {image_key(root / key, root): sha for sha, (key, _) in first.items()}
        for cell in fresh:
            computed.setdefault(sha_of_key[cell.image], []).append(
                [cell.row, cell.col, cell.group, dict(cell.probs)]
            )
        _store(factory, fingerprint, computed)
    out: list[Any] = []
    for key, sha, label in images:
        written = image_key(root / key, root)
        for row, col, group, probs in cached.get(sha) or computed.get(sha, []):
            out.append(
                CellPseudoLabel(
                    image=written,
                    row=int(row),
                    col=int(col),
                    label=decide_label(str(group), label, prompts, classes),
                    group=str(group),
                    probs={str(k): float(v) for k, v in probs.items()},
                )
            )
    hits = sum(1 for _, sha, _ in images if sha in cached)
    return out, {"cached": hits, "computed": len(images) - hits}
