"""Every module that defines tables, imported for Alembic and ``create_all``.

Add a domain's ``models`` module here when it defines tables.
"""

from __future__ import annotations

import importlib

from sqlalchemy import MetaData

MODEL_MODULES: list[str] = [
    "app.auth.models",
    "app.projects.models",
    "app.images.models",
    "app.labels.models",
    "app.jobs.models",
    "app.modelversions.models",
    "app.predictions.models",
    "app.retraining.models",
    "app.installation.models",
    "app.webhooks.models",
    "app.imports.models",
]


def load_all_models() -> MetaData:
    """Import every model module so all tables are on ``Base.metadata``; return it."""
    from app.db import Base

    for name in MODEL_MODULES:
        importlib.import_module(name)
    return Base.metadata
