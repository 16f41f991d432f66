"""REST inference: which models answer a request, running them off the event loop, and
batch prediction jobs over stored images.

Synchronous requests run in a thread pool owned by the app (``InferenceState`` on
``app.state``) with Predictors kept loaded in an LRU cache; batch jobs are ordinary
``predict`` jobs of the job service, their results read back from the predictions table.
"""

from __future__ import annotations

import asyncio
import base64
import datetime as dt
import io
import logging
import time
from collections.abc import AsyncIterator, Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from fastapi import FastAPI
from sqlalchemy import select
from sqlalchemy.orm import Session

from app import multipart
from app.auth import service as auth_service
from app.auth.models import Role, User
from app.config import Settings
from app.db import utcnow
from app.errors import ProblemError
from app.imagebudget import lower_thread_priority
from app.images.models import Image
from app.images.upload import SNIFF_BYTES, sanitise_filename, sniff
from app.inference.limits import ConcurrencyLimiter
from app.jobs import service as jobs
from app.jobs.models import Job, JobKind, JobState
from app.modelversions.models import ModelVersion
from app.modelversions.service import RegistryError
from app.predictions.models import Prediction
from app.projects.models import Project
from app.queue import QueueUnavailable
from app.ratelimit import RateLimiter
from app.serving import service as serving_service
from app.serving.predictors import BundleRef, PredictorCache, PredictorConfig
from ml.errors import GridError, ImageError, SeagrassError
from ml.grid import grid_cells, validate_grid

log = logging.getLogger(__name__)

# Raw image bodies accepted besides multipart (a robot posting a frame as is).
IMAGE_MEDIA_TYPES = frozenset(
    {"image/jpeg", "image/png", "image/tiff", "image/webp", "image/bmp", "image/x-ms-bmp"}
)
FORM_FIELDS = ("project_id", "model_version_id", "rows", "cols", "overlay")
MAX_FIELD_BYTES = 1024
BATCH_SOURCE = "predict_api"


# ------------------------------------------------------------------ per-app state


@dataclass
class InferenceState:
    """Everything the inference endpoints keep between requests, one per app."""

    settings: Settings
    cache: PredictorCache
    rate: RateLimiter
    concurrency: ConcurrencyLimiter
    executor: ThreadPoolExecutor
    torch_threads: int = 0

    def close(self) -> None:
        self.executor.shutdown(wait=False, cancel_futures=True)
        self.cache.clear()


def _torch_threads(settings: Settings) -> int:
    return settings.predict_torch_threads or settings.api_torch_threads


def create_state(app: FastAPI) -> InferenceState:
    settings: Settings = app.state.settings
    threads = _torch_threads(settings)
    if threads:
        import torch

        # Torch's intra-op pool is per process: this is the API process's budget.
        torch.set_num_threads(threads)
    state = InferenceState(
        settings=settings,
        cache=PredictorCache(
            app.state.storage, PredictorConfig.of(settings), size=settings.predict_cache_size
        ),
        rate=RateLimiter(
            settings.predict_rate_per_minute,
            settings.predict_rate_burst,
            what="predictions per user",
        ),
        concurrency=ConcurrencyLimiter(
            settings.predict_max_concurrent_per_token, settings.predict_max_concurrent
        ),
        # Predictions run at the decode threads' lower priority: a second of inference
        # then delays a quick request (a listing, a cell save) by little on a busy CPU.
        executor=ThreadPoolExecutor(
            max_workers=settings.predict_max_concurrent,
            thread_name_prefix="predict",
            initializer=lower_thread_priority,
        ),
        torch_threads=threads,
    )
    app.router.on_shutdown.append(state.close)
    return state


def get_state(app: FastAPI) -> InferenceState:
    """The app's inference state, made on first use (called on the event loop only)."""
    state: InferenceState | None = getattr(app.state, "inference", None)
    if state is None:
        state = create_state(app)
        app.state.inference = state
    return state


def caller_key(user: User) -> str:
    """Rate-limit and concurrency key: the user, whichever of their API tokens or
    browser sessions sends the request (more tokens do not buy more predictions)."""
    return f"user:{user.id}"


# ------------------------------------------------------------------ request body


@dataclass
class PredictBody:
    data: bytes | None = None
    filename: str = "image"
    fields: dict[str, str] = field(default_factory=dict)
    files: int = 0


class _Collect:
    """One part's bytes in memory, at most ``limit`` of them (None: the body's limit)."""

    def __init__(self, name: str, limit: int | None, on_end: Callable[[_Collect], None]) -> None:
        self.name = name
        self.limit = limit
        self.buffer = bytearray()
        self._on_end = on_end

    def data(self, chunk: memoryview) -> None:
        self.buffer += chunk
        if self.limit is not None and len(self.buffer) > self.limit:
            raise ProblemError(422, f"form field {self.name!r} is longer than 1 KiB")

    def end(self) -> None:
        self._on_end(self)


async def read_predict_body(
    chunks: AsyncIterator[bytes], content_type: str, content_length: str | None, max_bytes: int
) -> PredictBody:
    """The image (multipart field ``file``, or a raw image body) and the form fields,
    with the size limit enforced as bytes arrive."""
    media, options = multipart.media_type(content_type)
    multipart.check_declared_length(content_length, max_bytes)
    if media in IMAGE_MEDIA_TYPES:
        return PredictBody(data=await read_limited(chunks, max_bytes), files=1)
    if media != multipart.MULTIPART:
        raise ProblemError(
            415,
            "send the image as multipart/form-data (field 'file') or as a raw image body "
            f"(Content-Type image/jpeg, image/png, ...); got {media or 'no content type'!r}",
        )
    body = PredictBody()

    def file_done(part: _Collect) -> None:
        body.files += 1
        if body.files > 1:
            raise ProblemError(
                400, "send one image per request; use POST /api/v1/predict/jobs for many"
            )
        body.data = bytes(part.buffer)

    def field_done(part: _Collect) -> None:
        body.fields[part.name] = part.buffer.decode("utf-8", "replace").strip()

    def on_part(headers: multipart.PartHeaders) -> _Collect | None:
        if headers.name == "file":
            body.filename = _display_name(headers.filename)
            return _Collect("file", None, file_done)
        # Other fields are read (within their limit) and only the known ones kept.
        known = headers.name in FORM_FIELDS
        return _Collect(headers.name, MAX_FIELD_BYTES, field_done if known else _ignore)

    reader = multipart.MultipartReader(multipart.boundary_of(options), on_part, max_bytes=max_bytes)
    await reader.read(chunks)
    return body


def _ignore(part: _Collect) -> None:
    return None


async def read_limited(chunks: AsyncIterator[bytes], max_bytes: int) -> bytes:
    out = bytearray()
    async for chunk in chunks:
        out += chunk
        if len(out) > max_bytes:
            raise ProblemError(413, multipart.too_large(max_bytes))
    return bytes(out)


def _display_name(raw: str | None) -> str:
    return sanitise_filename(raw) if raw else "image"


def check_image_bytes(data: bytes | None, max_pixels: int) -> bytes:
    """Refuse what is not an image from its header, with the matching status."""
    if data is None:
        raise ProblemError(400, "no image: send it in the multipart field 'file'")
    reason = sniff(data[:SNIFF_BYTES], complete=len(data) <= SNIFF_BYTES, max_pixels=max_pixels)
    if reason is None:
        return data
    if reason.startswith("empty"):
        raise ProblemError(400, "the image is empty (0 bytes)")
    if reason.startswith("not an image"):
        raise ProblemError(415, "the file is not an image (JPEG, PNG, TIFF, WebP or BMP)")
    if reason.startswith("too many pixels"):
        raise ProblemError(413, f"image has {reason}")
    raise ProblemError(422, reason)


def parse_int(name: str, value: str | int | None, low: int, high: int) -> int | None:
    if value is None or value == "":
        return None
    try:
        number = int(value)
    except (TypeError, ValueError):
        raise ProblemError(422, f"{name}: expected an integer, got {str(value)[:40]!r}") from None
    if not low <= number <= high:
        raise ProblemError(422, f"{name}: must be between {low} and {high}, got {number}")
    return number


def parse_bool(name: str, value: str | bool | None) -> bool:
    if value is None or value == "" or isinstance(value, bool):
        return bool(value)
    text = value.strip().lower()
    if text in ("1", "true", "yes", "on"):
        return True
    if text in ("0", "false", "no", "off"):
        return False
    raise ProblemError(422, f"{name}: expected true or false, got {value[:40]!r}")


# ------------------------------------------------------------------ which models


@dataclass
class ResolvedModels:
    project: Project
    versions: list[ModelVersion]
    # The registry version that answered (an ensemble row, or the one model).
    version: ModelVersion | None = None

    @property
    def refs(self) -> tuple[BundleRef, ...]:
        return tuple(BundleRef.of(v) for v in self.versions)

    def describe(self) -> list[dict[str, Any]]:
        return [
            {"id": v.id, "kind": v.kind, "status": v.status, "file_sha256": v.file_sha256}
            for v in self.versions
        ]


def member_project(session: Session, user: User, project_id: int) -> Project:
    project = session.get(Project, project_id)
    if project is None or auth_service.effective_role(session, user, project_id) is None:
        raise ProblemError(404, f"project {project_id} not found")
    return project


def resolve_models(
    session: Session, user: User, project_id: int | None, version_id: int | None
) -> ResolvedModels:
    """Models for a request (what serves the project unless a version is given);
    projects and versions the caller cannot see answer 404."""
    if version_id is not None:
        version = session.get(ModelVersion, version_id)
        visible = version is not None and (
            auth_service.effective_role(session, user, version.project_id) is not None
        )
        if version is None or not visible or (project_id not in (None, version.project_id)):
            raise ProblemError(404, f"model version {version_id} not found")
        project = member_project(session, user, version.project_id)
    elif project_id is None:
        raise ProblemError(422, "give project_id (its active models answer) or model_version_id")
    else:
        project = member_project(session, user, project_id)
    try:
        chosen, members = serving_service.version_for_request(session, project.id, version_id)
    except RegistryError as exc:
        raise ProblemError(exc.status, exc.detail) from None
    return ResolvedModels(project=project, versions=members, version=chosen)


# ------------------------------------------------------------------ running


@dataclass
class PredictOutcome:
    prediction: dict[str, Any]
    overlay_png: bytes | None
    seconds: float


def infer(
    cache: PredictorCache,
    refs: tuple[BundleRef, ...],
    rows: int,
    cols: int,
    data: bytes,
    name: str,
    overlay: bool,
) -> PredictOutcome:
    """Runs in an inference thread: load (or reuse) the Predictor, decode, predict."""
    started = time.perf_counter()
    try:
        predictor = cache.get(refs, rows, cols)
        loaded = predictor.load(data)
        prediction = predictor.predict(loaded, name=name)
    except ImageError as exc:
        raise ProblemError(422, str(exc).removeprefix("uploaded image: ")) from None
    except GridError as exc:
        raise ProblemError(422, str(exc)) from None
    except SeagrassError as exc:
        log.error("inference failed: %s", exc)
        raise ProblemError(500, f"the model could not be loaded or run: {exc}") from None
    png = None
    if overlay:
        from ml.overlay import render_overlay

        out = io.BytesIO()
        render_overlay(loaded.image, prediction).save(out, format="PNG", optimize=False)
        png = out.getvalue()
    return PredictOutcome(prediction.to_json(), png, time.perf_counter() - started)


async def run_inference(
    state: InferenceState,
    refs: tuple[BundleRef, ...],
    rows: int,
    cols: int,
    data: bytes,
    name: str,
    overlay: bool,
) -> PredictOutcome:
    loop = asyncio.get_running_loop()
    return await loop.run_in_executor(
        state.executor, infer, state.cache, refs, rows, cols, data, name, overlay
    )


def check_grid(
    rows: int | None, cols: int | None, project: Project, max_grid: int
) -> tuple[int, int]:
    rows = project.grid_rows if rows is None else rows
    cols = project.grid_cols if cols is None else cols
    try:
        validate_grid(rows, cols)
    except GridError as exc:
        raise ProblemError(422, str(exc)) from None
    if rows > max_grid or cols > max_grid:
        raise ProblemError(
            422, f"grid of {rows} x {cols} exceeds the maximum of {max_grid} per side"
        )
    return rows, cols


def response_body(
    outcome: PredictOutcome, project_id: int, versions: list[dict[str, Any]], overlay: bool
) -> dict[str, Any]:
    body = dict(outcome.prediction)
    body["project_id"] = project_id
    body["model_versions"] = versions
    body["inference_ms"] = round(outcome.seconds * 1000, 2)
    if overlay and outcome.overlay_png is not None:
        body["overlay_png"] = base64.b64encode(outcome.overlay_png).decode("ascii")
    return body


# ------------------------------------------------------------------ batch jobs


def batch_version(
    session: Session, project_id: int, version_id: int | None, user: User
) -> ModelVersion:
    """One registry version for a predict job (its predictions are stored per version):
    the given one, else what serves the project (its ensemble row registered if new)."""
    if version_id is not None:
        version = session.get(ModelVersion, version_id)
        if version is None or version.project_id != project_id:
            raise ProblemError(404, f"model version {version_id} not found")
        return version
    answer = serving_service.ensure_version(
        session, serving_service.serving(session, project_id), user.id
    )
    if answer.version is None:
        raise ProblemError(
            422,
            f"project {project_id} has no active model: press Train, promote a model "
            "version or pass model_version_id",
        )
    return answer.version


def submit_batch(
    session: Session,
    queue: Any,
    project: Project,
    user: User,
    image_ids: Sequence[int],
    version: ModelVersion,
    uploads: list[dict[str, Any]] | None = None,
) -> Job:
    unique = sorted(set(int(i) for i in image_ids))
    try:
        return jobs.submit_job(
            session,
            queue,
            project_id=project.id,
            kind=JobKind.predict.value,
            inputs={
                "image_ids": unique,
                "model_version_id": version.id,
                # Stored predictions of this version are the same; no need to redo them.
                "skip_existing": True,
                "source": BATCH_SOURCE,
                **({"uploads": uploads} if uploads is not None else {}),
            },
            user_id=user.id,
        )
    except QueueUnavailable as exc:
        raise ProblemError(503, exc.detail) from None
    except jobs.JobError as exc:
        raise ProblemError(exc.status, exc.detail) from None


def check_image_ids(session: Session, project: Project, image_ids: Sequence[int]) -> list[int]:
    unique = sorted(set(image_ids))
    if any(not 1 <= i <= 2**31 - 1 for i in unique):
        raise ProblemError(422, "image_ids: ids are positive 32-bit integers")
    found = set(
        session.scalars(
            select(Image.id).where(Image.project_id == project.id, Image.id.in_(unique))
        )
    )
    missing = [i for i in unique if i not in found]
    if missing:
        shown = ", ".join(str(i) for i in missing[:5]) + (", ..." if len(missing) > 5 else "")
        raise ProblemError(
            404, f"{len(missing)} image id(s) not found in project {project.id}: {shown}"
        )
    return unique


def get_batch_job(session: Session, user: User, job_id: int) -> Job:
    """A predict job the caller can see (viewer of its project); others answer 404."""
    job = session.get(Job, job_id)
    if (
        job is None
        or job.kind != JobKind.predict.value
        or auth_service.effective_role(session, user, job.project_id) is None
    ):
        raise ProblemError(404, f"prediction job {job_id} not found")
    return job


def can_write(session: Session, user: User, project_id: int) -> bool:
    role = auth_service.effective_role(session, user, project_id)
    return role is not None and role.rank >= Role.annotator.rank


def expires_at(job: Job, ttl_s: int) -> dt.datetime | None:
    if job.finished_at is None:
        return None
    return job.finished_at + dt.timedelta(seconds=ttl_s)


def prediction_record(image: Image, row: Prediction, classes: list[str]) -> dict[str, Any]:
    """A stored prediction as the prediction JSON (see ml.image_prediction)."""
    rows, cols = int(row.rows), int(row.cols)
    probs = np.asarray(row.probs, dtype=np.float64).reshape(rows * cols, -1)
    labels = probs.argmax(axis=1)
    cells = grid_cells(image.width, image.height, rows, cols)
    return {
        "image": image.original_filename,
        "image_id": image.id,
        "width": image.width,
        "height": image.height,
        "rows": rows,
        "cols": cols,
        "classes": list(classes),
        "patches": [
            {
                **cell.to_dict(),
                "label": classes[int(labels[i])]
                if int(labels[i]) < len(classes)
                else str(labels[i]),
                "probs": [float(p) for p in probs[i]],
            }
            for i, cell in enumerate(cells)
        ],
    }


def batch_results(session: Session, job: Job, ttl_s: int) -> dict[str, Any]:
    if job.state != JobState.succeeded.value:
        if job.state in (JobState.failed.value, JobState.cancelled.value):
            raise ProblemError(
                409, f"prediction job {job.id} {job.state}: {job.error or job.message}"
            )
        raise ProblemError(
            409, f"prediction job {job.id} is {job.state} ({job.progress:.0%}); poll its status"
        )
    expiry = expires_at(job, ttl_s)
    if expiry is not None and utcnow() > expiry:
        raise ProblemError(
            410, f"results of prediction job {job.id} expired at {expiry.isoformat()}"
        )
    inputs = job.inputs or {}
    version_id = int(
        inputs.get("model_version_id") or (job.result or {}).get("model_version_id") or 0
    )
    image_ids = [int(i) for i in inputs.get("image_ids") or []]
    version = session.get(ModelVersion, version_id)
    classes = list(version.classes) if version is not None else []
    images = {
        image.id: image for image in session.scalars(select(Image).where(Image.id.in_(image_ids)))
    }
    stored = {
        row.image_id: row
        for row in session.scalars(
            select(Prediction).where(
                Prediction.model_version_id == version_id, Prediction.image_id.in_(image_ids)
            )
        )
    }
    items = [
        prediction_record(images[i], stored[i], classes)
        for i in image_ids
        if i in images and i in stored
    ]
    missing = [i for i in image_ids if i not in images or i not in stored]
    return {
        "job_id": job.id,
        "model_version_id": version_id,
        "expires_at": expiry,
        "items": items,
        "failed": list((job.result or {}).get("failed", [])),
        "missing": missing,
        "uploads": inputs.get("uploads"),
    }
