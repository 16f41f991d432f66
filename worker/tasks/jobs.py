"""One task per job kind. A task receives only the job id; the job row holds the inputs,
and ``app.jobs.service.run_job`` does the lifecycle (running, heartbeat, progress,
cancellation, final state). Late acknowledgement and reject-on-worker-loss are set in
``app.queue.celery_config``."""

from __future__ import annotations

from app.jobs.service import JobFunction, run_job
from app.modelversions import service as models
from app.predictions import service as predictions
from app.retraining import service as retraining
from worker.celery_app import app, session_factory, settings


def _run(job_id: int, function: JobFunction) -> str:
    return run_job(session_factory(), int(job_id), function, settings)


@app.task(name="seagrass.pseudo_label")
def pseudo_label(job_id: int) -> str:
    return _run(job_id, models.run_pseudo_label)


@app.task(name="seagrass.pretrain_simclr")
def pretrain_simclr(job_id: int) -> str:
    return _run(job_id, models.run_pretrain_simclr)


@app.task(name="seagrass.train_seafeats")
def train_seafeats(job_id: int) -> str:
    state = _run(job_id, models.run_train_seafeats)
    models.after_training(session_factory(), int(job_id))
    retraining.after_model_registered(session_factory(), int(job_id))
    return state


@app.task(name="seagrass.train_seaclip")
def train_seaclip(job_id: int) -> str:
    state = _run(job_id, models.run_train_seaclip)
    models.after_training(session_factory(), int(job_id))
    retraining.after_model_registered(session_factory(), int(job_id))
    return state


@app.task(name="seagrass.predict")
def predict(job_id: int) -> str:
    return _run(job_id, predictions.run_predict)


@app.task(name="seagrass.evaluate")
def evaluate(job_id: int) -> str:
    return _run(job_id, models.run_evaluate)


@app.task(name="seagrass.export")
def export(job_id: int) -> str:
    return _run(job_id, models.run_export)
