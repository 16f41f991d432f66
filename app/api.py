"""The routers mounted under ``/api/v1``, in one explicit list.

Each domain's ``views`` module has a module-level ``router`` (a FastAPI APIRouter whose
paths start below /api/v1, e.g. ``/projects/{project_id}/images``). Import yours here
and add it to ``ROUTERS``.
"""

from __future__ import annotations

import functools

from fastapi import APIRouter

from app.auth import views as auth
from app.cover import views as cover
from app.exports import views as exports
from app.flows import progress_views as progress
from app.flows import retrain_views
from app.flows import views as flows
from app.images import survey_views as surveys
from app.images import views as images
from app.imports import point_views as point_imports
from app.imports import views as imports
from app.inference import views as inference
from app.installation import views as installation
from app.jobs import views as jobs
from app.labels import views as labels
from app.modelversions import views as modelversions
from app.predictions import views as predictions
from app.projects import views as projects
from app.retraining import views as retraining
from app.review import views as review
from app.uiconfig import views as uiconfig
from app.webhooks import views as webhooks

ROUTERS: tuple[APIRouter, ...] = (
    auth.router,
    projects.router,
    images.router,
    surveys.router,
    labels.router,
    installation.router,
    imports.router,
    point_imports.router,
    exports.router,
    cover.router,
    modelversions.router,
    predictions.router,
    jobs.router,
    inference.router,
    review.router,
    retraining.router,
    flows.router,
    progress.router,
    retrain_views.router,
    webhooks.router,
    uiconfig.router,
)


@functools.cache
def api_router() -> APIRouter:
    # Built once per process: FastAPI builds each route's handler (dependencies, models)
    # when a router is included and keeps it on the router object, so every further app
    # (one per API test) reuses that work instead of repeating it.
    api = APIRouter(prefix="/api/v1")
    for router in ROUTERS:
        api.include_router(router)
    return api
