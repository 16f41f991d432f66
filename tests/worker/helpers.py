"""Builders shared by the job tests: a project with stored, tagged synthetic images,
model versions with real bundle files, and a real worker subprocess."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy.orm import Session, sessionmaker

from app.images.models import Image
from app.labels.models import ImageLabel, PatchLabel
from app.modelversions.models import ModelVersion
from app.projects.models import DEFAULT_CLASSES, DEFAULT_PROMPTS, Project
from app.storage import Storage
from ml.bundle import new_bundle, save_bundle
from ml.labels import read_cell_label_rows
from ml.synthetic import make_survey

REPO_ROOT = Path(__file__).resolve().parents[2]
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


def worker_env(
    database_url: str, storage_dir: Path, broker_url: str, broker_dir: Path, **extra: str
) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SEAGRASS_")}
    env.update(
        SEAGRASS_DATA_DIR=str(storage_dir.parent),
        SEAGRASS_DATABASE_URL=database_url,
        SEAGRASS_STORAGE_DIR=str(storage_dir),
        SEAGRASS_BROKER_URL=broker_url,
        SEAGRASS_BROKER_DIR=str(broker_dir),
        SEAGRASS_WORKER_TORCH_THREADS="1",
        SEAGRASS_JOB_HEARTBEAT_S="0.5",
        SEAGRASS_JOB_STALE_AFTER_S="3",
        SEAGRASS_BROKER_POLL_INTERVAL_S="0.02",
        PYTHONPATH=str(REPO_ROOT),
        OMP_NUM_THREADS="1",
    )
    env.update(extra)
    return env


class WorkerProcess:
    """A real ``celery -A worker.celery_app worker`` subprocess, ready when it says so."""

    def __init__(
        self,
        env: dict[str, str],
        log_path: Path,
        pool: str = "solo",
        concurrency: int = 1,
        queues: str = "cpu,train,inference",
    ) -> None:
        self.log_path = log_path
        self.log = log_path.open("wb")
        argv = [
            sys.executable,
            "-m",
            "celery",
            "-A",
            "worker.celery_app",
            "worker",
            "--queues",
            queues,
            "--pool",
            pool,
            "--concurrency",
            str(concurrency),
            "--loglevel",
            "INFO",
            "--without-gossip",
            "--without-mingle",
            "--without-heartbeat",
            "--hostname",
            f"test-{os.getpid()}-{time.monotonic_ns()}@%h",
        ]
        self.process = subprocess.Popen(
            argv,
            env=env,
            cwd=REPO_ROOT,
            stdout=self.log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )

    def text(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_ready(self, timeout_s: float = 60.0) -> WorkerProcess:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if "ready." in self.text():
                return self
            if self.process.poll() is not None:
                raise AssertionError(f"worker exited early:\n{self.text()[-3000:]}")
            time.sleep(0.1)
        raise AssertionError(f"worker not ready after {timeout_s}s:\n{self.text()[-3000:]}")

    def kill(self) -> None:
        if self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait(timeout=10)

    def stop(self, grace_s: float = 3.0) -> None:
        """Warm shutdown (SIGTERM), killed if it takes longer than ``grace_s``."""
        if self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(timeout=grace_s)
            except subprocess.TimeoutExpired:
                self.kill()
        if not self.log.closed:
            self.log.close()


def wait_for(
    factory: sessionmaker[Session],
    job_id: int,
    done: Callable[[Any], bool],
    timeout_s: float = 60.0,
    on_poll: Callable[[Any], None] | None = None,
    worker: WorkerProcess | None = None,
) -> Any:
    """Poll the job row until ``done(job)``; returns the job."""
    from app.jobs.models import Job

    deadline = time.monotonic() + timeout_s
    while True:
        with factory() as session:
            job = session.get(Job, job_id)
            assert job is not None
            if on_poll is not None:
                on_poll(job)
            if done(job):
                return job
        if time.monotonic() > deadline:
            tail = worker.text()[-4000:] if worker is not None else ""
            raise AssertionError(f"job {job_id} stuck in {job.state} ({job.message}){tail}")
        time.sleep(0.05)
