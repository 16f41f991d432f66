"""What ``GET /api/v1/capabilities`` and ``GET /api/v1/model-kinds`` answer."""

from __future__ import annotations

import datetime as dt

from pydantic import BaseModel


class WeightStatusRead(BaseModel):
    available: bool
    name: str
    # Where the file lies on the server; shown to site admins only.
    path: str | None = None
    reason: str | None = None
    how_to_add: str | None = None


class WorkerRead(BaseModel):
    name: str
    device: str
    seen_at: dt.datetime


class QueueRead(BaseModel):
    live: bool
    workers: list[WorkerRead]


class CapabilitiesRead(BaseModel):
    clip: WeightStatusRead
    imagenet_resnet18: WeightStatusRead
    # The API process's own device (synchronous /predict runs there).
    device: str
    broker: str
    queues: dict[str, QueueRead]
    # Tile URL template for the cover report's map; empty: drawn without tiles.
    map_tile_url: str = ""


class ModelKindRead(BaseModel):
    """One entry of the ``ml.kinds`` registry, for the UI's names and scripts."""

    name: str
    title: str
    # "bundle", "encoder" or "ensemble".
    artefact: str
    description: str
    # The job kind that trains it, if the service trains it.
    job_kind: str | None
    # Whether the ensemble combines it (automatic retraining trains these).
    ensemble_member: bool
