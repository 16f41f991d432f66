"""One task per job kind. A task receives only the job id; the job row holds the inputs,
and ``app.jobs.service.run_job`` does the lifecycle (running, heartbeat, progress,
cancellation, final state). The runners live in ``app.flows``. Late acknowledgement and
reject-on-worker-loss are set in ``app.queue.celery_config``."""

from __future__ import annotations

from app.flows import evaluation, exporting, predicting, recipe, training
from app.flows.after_training import on_training_succeeded
from app.jobs.service import JobFunction, run_job
from worker.celery_app import app, session_factory, settings


def _run(job_id: int, function: JobFunction) -> str:
    return run_job(session_factory(), int(job_id), function, settings)


@app.task(name="seagrass.pseudo_label")
def pseudo_label(job_id: int) -> str:
    return _run(job_id, training.run_pseudo_label)


@app.task(name="seagrass.pretrain_simclr")
def pretrain_simclr(job_id: int) -> str:
    return _run(job_id, training.run_pretrain_simclr)


@app.task(name="seagrass.train_seafeats")
def train_seafeats(job_id: int) -> str:
    state = _run(job_id, training.run_train_seafeats)
    on_training_succeeded(session_factory(), int(job_id))
    return state


@app.task(name="seagrass.train_seaclip")
def train_seaclip(job_id: int) -> str:
    state = _run(job_id, training.run_train_seaclip)
    on_training_succeeded(session_factory(), int(job_id))
    return state


@app.task(name="seagrass.predict")
def predict(job_id: int) -> str:
    return _run(job_id, predicting.run_predict)


@app.task(name="seagrass.evaluate")
def evaluate(job_id: int) -> str:
    return _run(job_id, evaluation.run_evaluate)


@app.task(name="seagrass.export")
def export(job_id: int) -> str:
    return _run(job_id, exporting.run_export)


@app.task(name="seagrass.train")
def train(job_id: int) -> str:
    """The paper's recipe as one chain of the jobs above (``app.flows.recipe``)."""
    return _run(job_id, recipe.runner(session_factory(), settings))
