"""Jobs API: the job kinds, submit, list (with ETag), get, cancel, retry, and
server-sent events."""

from __future__ import annotations

import asyncio
import hashlib
import json
from collections.abc import AsyncIterator, Iterator
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response
from fastapi.responses import StreamingResponse
from starlette.background import BackgroundTask

from app.auth.deps import AnnotatorAccess, CurrentUser, ViewerAccess
from app.deps import DbId, SessionDep, StorageDep
from app.errors import ProblemError, problem_responses
from app.jobs import inputs, service
from app.jobs.events import JobEventHub, TooManyStreams
from app.jobs.kinds import JOB_KINDS, InvalidParams
from app.jobs.models import JobState
from app.jobs.params import MAX_IMAGE_IDS
from app.jobs.schemas import JobKindRead, JobList, JobOut, JobSubmit
from app.queue import QueueClient, get_queue_client
from app.storage import ObjectNotFound

router = APIRouter(tags=["jobs"])

SSE_KEEPALIVE_S = 15.0
# A job request's body: room for the most image ids a job takes (ten digits, a comma
# and some white space each), and no more.
JOB_BODY_BYTES = 64 * 1024 + MAX_IMAGE_IDS * 16
# Seconds an EventSource waits before reconnecting.
SSE_RETRY_S = 2


def queue_client(request: Request) -> QueueClient:
    """The app's queue client (tests and ``create_app`` may set ``app.state.queue``)."""
    client = getattr(request.app.state, "queue", None)
    return client if client is not None else get_queue_client(request.app.state.settings)


QueueDep = Annotated[QueueClient, Depends(queue_client)]


def job_problem(exc: service.JobError) -> ProblemError:
    extra: dict[str, Any] = {}
    if isinstance(exc, service.JobConflict):
        extra["existing_job"] = JobOut.model_validate(exc.existing).model_dump(mode="json")
    return ProblemError(exc.status, exc.detail, **extra)


def validate_params(kind: str, params: dict[str, Any]) -> dict[str, Any]:
    try:
        parsed = JOB_KINDS[kind].parse(params)
    except InvalidParams as exc:
        raise ProblemError(422, str(exc)) from None
    return parsed.model_dump(mode="json", exclude_none=True)


@router.get("/job-kinds")
def job_kinds(user: CurrentUser) -> list[JobKindRead]:
    """The job-kind registry in its order: each kind's name for people, its parameters'
    JSON Schema, queue, and how the Jobs screen offers it."""
    return [JobKindRead.of(spec) for spec in JOB_KINDS.values()]


@router.post(
    "/projects/{project_id}/jobs",
    status_code=202,
    responses=problem_responses(404, 409, 413, 422, 503),
    max_body_size=JOB_BODY_BYTES,
)
def submit_job(
    body: JobSubmit,
    access: AnnotatorAccess,
    session: SessionDep,
    queue: QueueDep,
) -> JobOut:
    """Start a job. ``params`` depend on ``kind`` (see the job schemas); training kinds
    run one at a time per project (409 names the job already running)."""
    params = validate_params(body.kind, body.params)
    try:
        params = inputs.check_inputs(session, access.project, body.kind, params)
        job = service.submit_job(
            session,
            queue,
            project_id=access.project.id,
            kind=body.kind,
            inputs=params,
            user_id=access.user.id,
        )
    except service.JobError as exc:
        raise job_problem(exc) from None
    return JobOut.model_validate(job)


@router.get(
    "/projects/{project_id}/jobs",
    response_model=JobList,
    responses={304: {"description": "Not modified (ETag matched)"}},
)
def list_jobs(
    request: Request,
    access: ViewerAccess,
    session: SessionDep,
    state: list[JobState] = Query(default=[]),
    kind: list[str] = Query(default=[], max_length=20),
    limit: int = Query(default=50, ge=1, le=500),
    before: int | None = Query(default=None, ge=1, le=2**62),
) -> Response:
    """Jobs of a project, newest first. Send ``If-None-Match`` to poll cheaply."""
    jobs = service.list_jobs(
        session, access.project.id, [s.value for s in state], kind, limit + 1, before
    )
    more = len(jobs) > limit
    jobs = jobs[:limit]
    body = JobList(
        items=[JobOut.model_validate(j) for j in jobs],
        next_before=jobs[-1].id if more and jobs else None,
    ).model_dump(mode="json")
    payload = json.dumps(body, sort_keys=True, separators=(",", ":")).encode()
    etag = '"' + hashlib.sha256(payload).hexdigest()[:32] + '"'
    headers = {"ETag": etag, "Cache-Control": "no-cache"}
    match = request.headers.get("if-none-match", "")
    if etag in [m.strip() for m in match.split(",")] or match.strip() == "*":
        return Response(status_code=304, headers=headers)
    return Response(payload, media_type="application/json", headers=headers)


@router.get(
    "/projects/{project_id}/jobs/events",
    responses={200: {"content": {"text/event-stream": {}}}, **problem_responses(429)},
)
async def job_events(
    request: Request,
    access: ViewerAccess,
    session: SessionDep,
    timeout: float = Query(
        default=300.0, gt=0, le=3600, description="close after this many seconds"
    ),
) -> StreamingResponse:
    """Server-sent events: one ``job`` event (a JobOut) per change of a project's jobs.

    The stream starts with the current state of recent jobs, then sends changes; it
    closes after ``timeout`` seconds and EventSource reconnects on its own. Each user
    may hold a few streams open at once (429 past that)."""
    hub: JobEventHub = request.app.state.job_events
    user_id, project_id = access.user.id, access.project.id
    try:
        release = hub.reserve(user_id)
    except TooManyStreams as exc:
        raise HTTPException(429, str(exc), {"Retry-After": str(SSE_RETRY_S)}) from None
    # The caller is known: give the request's connection back before the long wait.
    session.close()
    loop = asyncio.get_running_loop()

    async def stream() -> AsyncIterator[bytes]:
        opened = loop.time()
        deadline = opened + timeout
        keepalive = opened + SSE_KEEPALIVE_S
        yield f"retry: {SSE_RETRY_S * 1000}\n\n".encode()
        try:
            async with hub.subscribe(project_id) as changes:
                while (now := loop.time()) < deadline:
                    if now >= keepalive:
                        # On the stream's own schedule, not reset by events: streams
                        # that received the same event do not all wake again together.
                        keepalive += SSE_KEEPALIVE_S * (1 + (now - keepalive) // SSE_KEEPALIVE_S)
                        yield b": keep-alive\n\n"
                    try:
                        event = await asyncio.wait_for(
                            changes.get(), timeout=min(deadline, keepalive) - now
                        )
                    except TimeoutError:
                        continue
                    # Whatever else is queued goes out in the same write.
                    events = [event]
                    while not changes.empty() and events[-1] is not None:
                        events.append(changes.get_nowait())
                    if events[-1] is None:
                        return  # fell behind: the client reconnects and starts afresh
                    yield b"".join(e for e in events if e is not None)
        finally:
            release()

    return StreamingResponse(
        stream(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        # Also when the stream never starts (the client left before the first byte).
        background=BackgroundTask(release),
    )


@router.get("/projects/{project_id}/jobs/{job_id}", responses=problem_responses(404))
def get_job(job_id: DbId, access: ViewerAccess, session: SessionDep) -> JobOut:
    try:
        return JobOut.model_validate(service.get_job(session, job_id, access.project.id))
    except service.JobError as exc:
        raise job_problem(exc) from None


@router.post("/projects/{project_id}/jobs/{job_id}/cancel", responses=problem_responses(404, 409))
def cancel_job(job_id: DbId, access: AnnotatorAccess, session: SessionDep) -> JobOut:
    """Cancel a job: queued jobs at once, running ones within one training batch."""
    try:
        job = service.get_job(session, job_id, access.project.id)
        return JobOut.model_validate(service.cancel_job(session, job))
    except service.JobError as exc:
        raise job_problem(exc) from None


@router.post(
    "/projects/{project_id}/jobs/{job_id}/retry",
    status_code=202,
    responses=problem_responses(404, 409, 503),
)
def retry_job(
    job_id: DbId,
    access: AnnotatorAccess,
    session: SessionDep,
    queue: QueueDep,
) -> JobOut:
    """Submit a failed or cancelled job again with the same inputs (a new job)."""
    try:
        job = service.get_job(session, job_id, access.project.id)
        return JobOut.model_validate(service.retry_job(session, queue, job, access.user.id))
    except service.JobError as exc:
        raise job_problem(exc) from None


@router.get(
    "/projects/{project_id}/jobs/{job_id}/file",
    response_class=StreamingResponse,
    responses={200: {"content": {"application/octet-stream": {}}}, **problem_responses(404, 409)},
)
def job_file(
    job_id: DbId,
    access: ViewerAccess,
    session: SessionDep,
    store: StorageDep,
) -> StreamingResponse:
    """Download the file an export job built."""
    try:
        job = service.get_job(session, job_id, access.project.id)
    except service.JobError as exc:
        raise job_problem(exc) from None
    result = job.result or {}
    if job.state != JobState.succeeded.value or "file_key" not in result:
        raise ProblemError(409, f"job {job_id} has no file (it is a {job.kind} job, {job.state})")
    try:
        handle = store.open(str(result["file_key"]))
    except ObjectNotFound:
        raise ProblemError(404, f"the file of job {job_id} is no longer stored") from None

    def chunks() -> Iterator[bytes]:
        with handle:
            while chunk := handle.read(1 << 16):
                yield chunk

    filename = str(result.get("filename", f"job-{job_id}")).replace('"', "")
    return StreamingResponse(
        chunks(),
        media_type=str(result.get("media_type", "application/octet-stream")),
        headers={"Content-Disposition": f'attachment; filename="{filename}"'},
    )
