"""CLIP pseudo-labels are computed once per image content and labelling setup: a second
run over the same images makes no CLIP pass, a new image or a changed prompt set does,
and a changed image label is re-decided from the cached groups."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select

from app.db import create_db_engine, make_sessionmaker
from app.retraining.models import PseudoLabelCache
from app.retraining.pseudo_cache import cached_pseudo_labels
from ml.clip import pseudo_label as pl
from ml.clip.loader import load_clip
from ml.clip.prompts import default_prompts, prompts_from_dict
from ml.synthetic import make_survey
from tests.support.tiny_clip import build_tiny_clip

CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]


def test_pseudo_labels_reused_per_image_and_prompt_set(
    database_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    factory = make_sessionmaker(create_db_engine(database_url))
    tiny = build_tiny_clip(tmp_path / "clip")
    clip = load_clip(str(tiny.config), str(tiny.checkpoint))
    survey = make_survey(tmp_path / "s", images=5, seed=0, rows=2, cols=2, cell_size=(16, 16))
    # Laid out as the service does: class folders of symlinks into the file store.
    root = tmp_path / "data"
    images = []
    for index, k in enumerate(survey.image_keys):
        link = root / k.split("/")[0] / f"{index}.png"
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(survey.root / k)
        key = f"{k.split('/')[0]}/{index}.png"
        images.append((key, hashlib.sha256(link.read_bytes()).hexdigest(), k.split("/")[0]))
    passes: list[int] = []
    real = pl.pseudo_label

    def counting(records: Any, **kwargs: Any) -> Any:
        passes.append(len(records))
        return real(records, **kwargs)

    monkeypatch.setattr(pl, "pseudo_label", counting)
    prompts = default_prompts(CLASSES)
    args: dict[str, Any] = {"clip": clip, "rows": 2, "cols": 2, "classes": CLASSES}

    first, counts = cached_pseudo_labels(factory, root, images[:3], prompts=prompts, **args)
    assert passes == [3] and counts == {"cached": 0, "computed": 3} and len(first) == 12
    direct = real(root, prompts=prompts, root=root, **args)
    by_cell = {(c.image, c.row, c.col): c for c in direct}
    for cell in first:  # the same verdicts as an uncached run
        ref = by_cell[(cell.image, cell.row, cell.col)]
        assert (cell.label, cell.group) == (ref.label, ref.group)
        assert cell.probs == pytest.approx(ref.probs, abs=1e-6)

    again, counts = cached_pseudo_labels(factory, root, images, prompts=prompts, **args)
    assert passes == [3, 2] and counts == {"cached": 3, "computed": 2} and len(again) == 20
    _, counts = cached_pseudo_labels(factory, root, images, prompts=prompts, **args)
    assert passes == [3, 2] and counts == {"cached": 5, "computed": 0}

    # A changed image label re-decides cells from the cached groups, no CLIP pass.
    key, sha, _ = images[1]
    relabelled, _ = cached_pseudo_labels(
        factory, root, [(key, sha, "Background")], prompts=prompts, **args
    )
    assert passes == [3, 2] and {c.label for c in relabelled} == {"Background"}

    # Another prompt set is another fingerprint: computed again.
    other = prompts_from_dict(
        {"groups": {"sand": ["sand"], "grass": ["green seagrass"]}, "background": ["sand"]}
    )
    _, counts = cached_pseudo_labels(factory, root, images[:2], prompts=other, **args)
    assert passes == [3, 2, 2] and counts["computed"] == 2
    with factory() as session:
        assert session.scalar(select(func.count(PseudoLabelCache.id))) == 7
