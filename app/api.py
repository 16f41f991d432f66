"""The routers mounted under ``/api/v1``, in one explicit list.

Each entry names a module with a module-level ``router`` (a FastAPI APIRouter whose
paths start below /api/v1, e.g. ``/projects/{project_id}/images``). Add your domain's
line here; a module listed as optional is skipped while it does not exist yet.
"""

from __future__ import annotations

import importlib

from fastapi import APIRouter

ROUTER_MODULES: list[str] = [
    "app.auth.views",
    "app.projects.views",
    "app.images.views",
    "app.labels.views",
    "app.installation.views",
]

# Domains built alongside the core; mounted when their module is present.
OPTIONAL_ROUTER_MODULES: list[str] = [
    "app.storage.views",
    "app.imports.views",
    "app.exports.views",
    "app.modelversions.views",
    "app.predictions.views",
    "app.jobs.views",
    "app.inference.views",
    "app.review.views",
    "app.retraining.views",
    "app.flows.views",
]


def _load(name: str, *, optional: bool) -> APIRouter | None:
    try:
        module = importlib.import_module(name)
    except ModuleNotFoundError as exc:
        # Only a missing module itself is tolerated, never a broken import inside it.
        if optional and exc.name is not None and name.startswith(exc.name):
            return None
        raise
    router: APIRouter = module.router
    return router


def api_router() -> APIRouter:
    api = APIRouter(prefix="/api/v1")
    for name in ROUTER_MODULES:
        router = _load(name, optional=False)
        assert router is not None
        api.include_router(router)
    for name in OPTIONAL_ROUTER_MODULES:
        router = _load(name, optional=True)
        if router is not None:
            api.include_router(router)
    return api
