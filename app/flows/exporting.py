"""The export job runner: one format rendered into the store, with the predictions of
what serves the project (``app.serving``)."""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from app.exports import service as exports
from app.exports.registry import EXPORTS
from app.flows import notify
from app.flows.training_data import JobInputError, job_params, project_of, storage
from app.jobs.models import Job
from app.jobs.params import ExportParams
from app.jobs.runner import JobHandle
from app.serving.service import serving


def run_export(session: Session, job: Job, handle: JobHandle) -> dict[str, Any]:
    """Render one export format into the store; the job result names the file."""
    name = job_params(job, ExportParams).format
    if name not in EXPORTS:
        raise JobInputError(f"unknown export format {name!r}; expected one of {', '.join(EXPORTS)}")
    fmt = EXPORTS[name]
    project = exports.export_project(project_of(session, job.project_id))
    shown = serving(session, project.id).version
    store = storage(handle.settings)
    handle.report(0.0, "exporting", force=True)
    pending: list[str] = []
    size = 0
    with store.open_writer() as writer:
        for piece in fmt.render(project, exports.iter_records(session, project, shown)):
            pending.append(piece)
            size += len(piece)
            if size >= 1 << 16:
                writer.write("".join(pending).encode())
                pending, size = [], 0
                handle.check_cancel()
        if pending:
            writer.write("".join(pending).encode())
        stored = writer.commit()
    session.commit()
    result = {
        "file_key": stored.key,
        "size": stored.size,
        "format": name,
        "filename": f"project-{project.id}-{fmt.filename}",
        "media_type": fmt.media_type,
    }
    notify.export_ready(session, job, result, handle.settings)
    return result
