"""Job request and response bodies, and the job-kind registry as the UI reads it.

A job's inputs are echoed as a bounded summary (long lists and strings cut, their full
sizes named), so a job list or an event stream stays small whatever a job was given.
"""

from __future__ import annotations

import datetime as dt
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, model_validator

from app.jobs.kinds import JobKind, JobKindSpec

# What the summary of a job's inputs keeps: list items, string characters, keys per
# object, and levels of nesting.
ECHO_ITEMS = 20
ECHO_CHARS = 200
ECHO_KEYS = 50
ECHO_DEPTH = 4


def summarise_inputs(value: Any, sizes: dict[str, int], path: str = "", depth: int = 0) -> Any:
    """``value`` with every list cut to ECHO_ITEMS items, string to ECHO_CHARS and
    object to ECHO_KEYS keys; the full size of each cut one goes to ``sizes``."""
    if isinstance(value, str):
        if len(value) <= ECHO_CHARS:
            return value
        sizes[path] = len(value)
        return value[:ECHO_CHARS] + "…"
    if isinstance(value, list | dict) and depth >= ECHO_DEPTH:
        sizes[path] = len(value)
        return [] if isinstance(value, list) else {}
    if isinstance(value, list):
        if len(value) > ECHO_ITEMS:
            sizes[path] = len(value)
        return [
            summarise_inputs(item, sizes, f"{path}.{i}", depth + 1)
            for i, item in enumerate(value[:ECHO_ITEMS])
        ]
    if isinstance(value, dict):
        if len(value) > ECHO_KEYS:
            sizes[path] = len(value)
        return {
            str(key)[:ECHO_CHARS]: summarise_inputs(
                item, sizes, f"{path}.{key}" if path else str(key)[:ECHO_CHARS], depth + 1
            )
            for key, item in list(value.items())[:ECHO_KEYS]
        }
    return value


class JobSubmit(BaseModel):
    model_config = ConfigDict(extra="forbid")

    kind: JobKind
    # Checked against the kind's schema (``GET /job-kinds`` serves each one).
    params: dict[str, Any] = Field(default_factory=dict)


class JobOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    project_id: int
    kind: str
    state: str
    progress: float
    stage: str
    message: str
    eta_at: dt.datetime | None
    created_at: dt.datetime
    updated_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    heartbeat_at: dt.datetime | None
    error: str | None
    # A bounded summary of the job's inputs (see summarise_inputs).
    inputs: dict[str, Any]
    # The full size of each input the summary cut (dotted path -> items or characters).
    input_sizes: dict[str, int] = Field(default_factory=dict)
    result: dict[str, Any] | None
    created_by: int | None
    cancel_requested: bool
    attempts: int
    retry_of: int | None
    worker: str | None
    # Set once summarised: pydantic runs this validator again on an instance nested in
    # another model (JobList), and a summary must not be summarised twice.
    _summarised: bool = PrivateAttr(default=False)

    @model_validator(mode="after")
    def _bounded_echo(self) -> JobOut:
        if self._summarised:
            return self
        self._summarised = True
        sizes: dict[str, int] = {}
        self.inputs = summarise_inputs(self.inputs, sizes)
        self.input_sizes = sizes
        return self


class JobList(BaseModel):
    items: list[JobOut]
    next_before: int | None = None


class FormFieldRead(BaseModel):
    name: str
    label: str
    choices: list[tuple[str, str]]


class JobCardRead(BaseModel):
    text: str
    data: Literal["tagged", "all"]
    fields: list[FormFieldRead]


class JobKindRead(BaseModel):
    name: str
    title: str
    queue: str
    # Whether only one job of the kind runs at a time per project (409 names the other).
    exclusive: bool
    # The model kind it trains (``GET /model-kinds``), if any.
    trains: str | None
    needs_clip: bool
    # What a job of it gives the person who starts it, in their words ("" for some).
    gives: str
    # How the Jobs screen offers it on its own; None where it does not.
    card: JobCardRead | None
    # JSON Schema of ``params`` for this kind: unknown keys are refused, sizes bounded.
    params_schema: dict[str, Any]

    @classmethod
    def of(cls, spec: JobKindSpec) -> JobKindRead:
        card = spec.card
        return cls(
            name=spec.name,
            title=spec.title,
            queue=spec.queue,
            exclusive=spec.exclusive,
            trains=spec.trains,
            needs_clip=spec.needs_clip,
            gives=spec.gives,
            card=None
            if card is None
            else JobCardRead(
                text=card.text,
                data=card.data,
                fields=[
                    FormFieldRead(name=f.name, label=f.label, choices=list(f.choices))
                    for f in card.fields
                ],
            ),
            params_schema=spec.params.model_json_schema(),
        )
