"""A training job's fixed scratch folder: shared by its retries, kept (checkpoint only)
when the job fails, removed when it succeeds; a checkpoint that cannot be resumed makes
the training start over; old folders are pruned."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy.orm import Session, sessionmaker

from app import migrate
from app.config import Settings
from app.db import create_db_engine, make_sessionmaker
from app.flows import checkpoints
from app.jobs.models import Job
from app.models import load_all_models
from app.projects.models import DEFAULT_CLASSES, Project
from ml.errors import CheckpointMismatch


@pytest.fixture
def factory(tmp_path: Path) -> Iterator[sessionmaker[Session]]:
    url = f"sqlite:///{tmp_path / 'db.sqlite'}"
    migrate.upgrade(url)
    load_all_models()
    engine = create_db_engine(url)
    yield make_sessionmaker(engine)
    engine.dispose()


def jobs_in_a_row(session: Session, kinds: list[str]) -> list[Job]:
    """Jobs each retrying the one before (``kinds`` in order)."""
    project = Project(name="p", classes=list(DEFAULT_CLASSES), prompts={})
    session.add(project)
    session.flush()
    made: list[Job] = []
    for kind in kinds:
        job = Job(project_id=project.id, kind=kind, retry_of=made[-1].id if made else None)
        session.add(job)
        session.flush()
        made.append(job)
    session.commit()
    return made


class Handle:
    job_id = 1

    def __init__(self) -> None:
        self.messages: list[str] = []

    def report(self, fraction: float, stage: str, message: str = "", force: bool = False) -> None:
        self.messages.append(message)


def test_retries_share_the_first_jobs_folder(factory: sessionmaker[Session]) -> None:
    with factory() as session:
        first, _second, third = jobs_in_a_row(session, ["train_seafeats"] * 3)
        assert checkpoints.first_of_retries(session, third) == first.id
        assert checkpoints.first_of_retries(session, first) == first.id
        _other, unlike = jobs_in_a_row(session, ["export", "train_seafeats"])
        assert checkpoints.first_of_retries(session, unlike) == unlike.id  # another kind


def test_folder_keeps_only_the_checkpoint_on_failure(
    factory: sessionmaker[Session], tmp_path: Path
) -> None:
    settings = Settings(scratch_dir=tmp_path / "scratch")
    with factory() as session:
        first, retry = jobs_in_a_row(session, ["train_seafeats"] * 2)
        with pytest.raises(RuntimeError), checkpoints.training_dir(settings, session, first) as d:
            (d / "data").mkdir()
            (d / "data" / "a.jpg").write_bytes(b"x")
            (d / "model.pt.ckpt").write_bytes(b"epochs")
            raise RuntimeError("disk on fire")
        folder = tmp_path / "scratch" / f"train-{first.id}"
        assert sorted(p.name for p in folder.iterdir()) == ["model.pt.ckpt"]
        with checkpoints.training_dir(settings, session, retry) as again:
            assert again == folder and (again / "model.pt.ckpt").read_bytes() == b"epochs"
        assert not folder.exists()  # the retry succeeded


def test_an_unusable_checkpoint_starts_the_training_over(tmp_path: Path) -> None:
    checkpoint = tmp_path / "model.pt.ckpt"
    calls: list[bool] = []

    def train(resume: bool) -> str:
        calls.append(resume)
        if resume:
            raise CheckpointMismatch("cannot resume: it was written with other settings")
        return "trained"

    handle = Handle()
    assert checkpoints.train_resuming(train, checkpoint, handle) == "trained"  # type: ignore[arg-type]
    assert calls == [False]  # no checkpoint: a fresh run
    checkpoint.write_bytes(b"old")
    assert checkpoints.train_resuming(train, checkpoint, handle) == "trained"  # type: ignore[arg-type]
    assert calls == [False, True, False] and not checkpoint.exists()
    assert "starts over" in handle.messages[-1]


def test_resumed_note_names_the_epoch() -> None:
    assert checkpoints.resumed_note({"resumed_after_epoch": None, "epochs_run": 5}) == (None, "")
    after, note = checkpoints.resumed_note({"resumed_after_epoch": 3, "epochs_run": 8})
    assert after == 3 and note.startswith("resumed from epoch 3 of 8")
    assert checkpoints.resumed_note(None) == (None, "")


def test_prune_removes_only_old_folders(tmp_path: Path) -> None:
    settings = Settings(scratch_dir=tmp_path / "scratch")
    old = tmp_path / "scratch" / "train-1"
    new = tmp_path / "scratch" / "train-2"
    other = tmp_path / "scratch" / "job-abc"
    for folder in (old, new, other):
        folder.mkdir(parents=True)
        (folder / "model.pt.ckpt").write_bytes(b"x")
    week_ago = time.time() - checkpoints.CHECKPOINT_KEEP_S - 60
    for path in (old, old / "model.pt.ckpt", other):
        os.utime(path, (week_ago, week_ago))
    assert checkpoints.prune_checkpoints(settings) == [old]
    assert not old.exists() and new.exists() and other.exists()
