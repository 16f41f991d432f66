"""Builders shared by the app, worker and bench tests: a project with stored, tagged
synthetic images, and model versions with real bundle files."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy.orm import Session

from app.images.models import Image
from app.labels.models import ImageLabel, PatchLabel
from app.modelversions.models import ModelVersion
from app.projects.models import DEFAULT_CLASSES, DEFAULT_PROMPTS, Project
from app.storage import Storage
from ml.bundle import new_bundle, save_bundle
from ml.labels import read_cell_label_rows
from ml.synthetic import make_survey

ROWS, COLS = 2, 3
CLASSES = [c["name"] for c in DEFAULT_CLASSES]


@dataclass
class SurveyProject:
    project_id: int
    image_ids: list[int]
    # image id -> {(row, col): true class index}
    truth: dict[int, dict[tuple[int, int], int]]


def make_project(
    session: Session,
    store: Storage,
    tmp: Path,
    *,
    images: int = 8,
    seed: int = 0,
    user_id: int | None = None,
    reviewed: int = 0,
    name: str = "Survey",
) -> SurveyProject:
    """A project on a ROWS x COLS grid with ``images`` tagged synthetic photos; the last
    ``reviewed`` images also get their true cells as reviewed patch labels."""
    survey = make_survey(
        tmp / f"survey-{seed}", images=images, seed=seed, rows=ROWS, cols=COLS, cell_size=(32, 32)
    )
    project = Project(
        name=name,
        classes=[dict(c) for c in DEFAULT_CLASSES],
        grid_rows=ROWS,
        grid_cols=COLS,
        prompts=dict(DEFAULT_PROMPTS),
        created_by=user_id,
    )
    session.add(project)
    session.flush()
    cells_by_key: dict[str, dict[tuple[int, int], int]] = {}
    for cell in read_cell_label_rows(survey.cells_csv):
        cells_by_key.setdefault(cell.image, {})[(cell.row, cell.col)] = CLASSES.index(cell.label)
    ids: list[int] = []
    truth: dict[int, dict[tuple[int, int], int]] = {}
    for index, key in enumerate(survey.image_keys):
        path = survey.root / key
        stored = store.put_bytes(path.read_bytes())
        image = Image(
            project_id=project.id,
            sha256=stored.key,
            original_filename=path.name,
            width=COLS * 32,
            height=ROWS * 32,
            size_bytes=stored.size,
            mime="image/png",
        )
        session.add(image)
        session.flush()
        session.add(ImageLabel(image_id=image.id, label=CLASSES.index(key.split("/")[0])))
        ids.append(image.id)
        truth[image.id] = cells_by_key[key]
        if index >= images - reviewed:
            for (row, col), label in cells_by_key[key].items():
                session.add(PatchLabel(image_id=image.id, row=row, col=col, label=label))
    session.commit()
    return SurveyProject(project_id=project.id, image_ids=ids, truth=truth)


def add_model_version(
    session: Session,
    store: Storage,
    tmp: Path,
    project_id: int,
    *,
    kind: str = "seafeats",
    status: str = "candidate",
    seed: int = 0,
) -> ModelVersion:
    """A version with a real (untrained) bundle file in the store."""
    import torch

    torch.manual_seed(seed)
    bundle = new_bundle(kind, CLASSES, rows=ROWS, cols=COLS, patch_size=32)
    path = tmp / f"bundle-{kind}-{seed}-{time.monotonic_ns()}.pt"
    sha = save_bundle(bundle, path)
    stored = store.put_bytes(path.read_bytes())
    assert stored.key == sha
    version = ModelVersion(
        project_id=project_id,
        kind=kind,
        file_key=stored.key,
        file_sha256=sha,
        file_size=stored.size,
        classes=list(CLASSES),
        status=status,
    )
    session.add(version)
    session.commit()
    return version
