"""The job kinds, in one registry that the API, the queue, the worker and the UI read.

A kind says what it is called for people, the schema of its parameters (strict and
bounded, ``app.jobs.params``), the function a worker runs for it, the queue it goes to,
whether only one job of it may be queued or running per project at a time, the model
kind it trains (``ml.kinds`` says which job trains which model kind), what follows a
job of it (the promotion rule after a training), and how the Jobs screen offers it on
its own. ``GET /api/v1/job-kinds`` serves it.

To add a kind: a member of ``JobKind`` and its ``JobKindSpec`` below, a parameters model
and a runner; the worker's task, the queue routing and the UI's cards follow from here.
"""

from __future__ import annotations

import enum
import importlib
from dataclasses import dataclass, field
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from app.deps import MAX_DB_ID
from app.jobs import params as p
from ml.errors import SeagrassError
from ml.kinds import MODEL_KINDS_REGISTRY


class JobKind(enum.StrEnum):
    """Each kind's name (its value is the member's name); its spec is in JOB_KINDS."""

    pseudo_label = enum.auto()
    pretrain_simclr = enum.auto()
    train_seafeats = enum.auto()
    train_seaclip = enum.auto()
    predict = enum.auto()
    evaluate = enum.auto()
    export = enum.auto()
    # The paper's recipe as one chain of the kinds above (app.flows.recipe).
    train = enum.auto()


@dataclass(frozen=True)
class FormField:
    """One parameter on the Jobs screen's form for a kind."""

    name: str
    label: str
    # (value, what it means) for a choice; a number or a checkbox otherwise.
    choices: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class JobCard:
    """How the Jobs screen offers a kind on its own (the experts' step cards)."""

    text: str
    # Which images it works on, for the check-before-starting dialog.
    data: Literal["tagged", "all"]
    fields: tuple[FormField, ...] = ()


@dataclass(frozen=True)
class JobKindSpec:
    kind: JobKind
    title: str
    params: type[p.JobParams]
    # "module:function" of the JobFunction a worker runs (``app.jobs.runner``).
    runner: str
    # The Celery queue (one of ``app.queue.QUEUES``) its task goes to.
    queue: str
    # One job of the kind at a time per project (two trainings of a kind would race).
    exclusive: bool = False
    # "module:function" called with (session factory, job id, refresh) after a job of
    # the kind finished, in the worker and in the Train chain.
    follows: str | None = None
    # Whether it needs CLIP's weights (the plan and the UI say so when they are missing).
    needs_clip: bool = False
    card: JobCard | None = None
    # What a job of the kind gives the person who starts it, in their words (Train's plan
    # says it for each step it runs).
    gives: str = ""
    # Input keys other code stores beside the parameters (never taken from the API).
    internal_inputs: frozenset[str] = field(default_factory=frozenset)

    @property
    def name(self) -> str:
        return self.kind.value

    @property
    def task_name(self) -> str:
        return f"seagrass.{self.kind.value}"

    @property
    def trains(self) -> str | None:
        """The model kind it trains (``ml.kinds``), if any."""
        for spec in MODEL_KINDS_REGISTRY.values():
            if spec.job_kind == self.kind.value:
                return spec.name
        return None

    def exclusive_key(self, project_id: int) -> str | None:
        """The key that holds one queued or running job per project: what it produces."""
        return f"{project_id}:{self.trains or self.name}" if self.exclusive else None

    def parse(self, values: dict[str, Any], *, internal: bool = False) -> p.JobParams:
        """The parameters as the kind's model; raise InvalidParams naming the field and
        its bound. ``internal`` lets through the keys other code stores beside them."""
        if internal:
            values = {k: v for k, v in values.items() if k not in self.internal_inputs}
        try:
            return self.params.model_validate(values)
        except ValidationError as exc:
            raise InvalidParams(p.describe_invalid(exc)) from None


class InvalidParams(SeagrassError):
    """Parameters that do not fit their kind's schema (the API answers 422; a worker
    fails the job, and running it again cannot help)."""

    retryable = False


class TaskPayload(BaseModel):
    """The message of every kind's task: only the job id (the row holds the inputs)."""

    model_config = ConfigDict(extra="forbid", strict=True)

    job_id: int = Field(ge=0, le=MAX_DB_ID)


def load(reference: str) -> Any:
    """The object a "module:attribute" reference names (how Celery and entry points
    name code too): the registry names runners without importing them, since they
    live in ``app.flows``, above this module."""
    module, _, attribute = reference.partition(":")
    return getattr(importlib.import_module(module), attribute)


_TRAINING = "app.flows.training"
_AFTER_TRAINING = "app.flows.after_training:on_training_succeeded"
_INIT_CHOICES = (
    ("active", "Active SeaFeats if any, else ImageNet weights"),
    ("imagenet", "ImageNet weights (EfficientNet-Lite0)"),
    ("simclr", "The project's SimCLR encoder (pretrain one first)"),
    ("random", "Random"),
)
_EPOCHS = FormField("epochs", "Epochs")
_PATCH = FormField("patch_size", "Patch size (px)")

# In the order the Jobs screen lists them.
JOB_KINDS: dict[str, JobKindSpec] = {
    spec.kind: spec
    for spec in (
        JobKindSpec(
            JobKind.pseudo_label,
            "CLIP pseudo-labels",
            p.PseudoLabelParams,
            f"{_TRAINING}:run_pseudo_label",
            # CLIP wants the GPU workers.
            queue="train",
            gives=("CLIP marks each patch of the tagged photos: the labels SeaCLIP learns from"),
            exclusive=True,
            needs_clip=True,
            card=JobCard(
                "Zero-shot CLIP marks each patch of the tagged images as background or "
                "seagrass: SeaCLIP's training labels.",
                "tagged",
                (_PATCH,),
            ),
        ),
        JobKindSpec(
            JobKind.pretrain_simclr,
            "SimCLR pretraining",
            p.PretrainParams,
            f"{_TRAINING}:run_pretrain_simclr",
            queue="train",
            gives=("learns what your photos look like, without tags, as SeaFeats' starting point"),
            exclusive=True,
            card=JobCard(
                "Self-supervised contrastive pretraining on every image's patches; no "
                "labels needed.",
                "all",
                (_EPOCHS, _PATCH),
            ),
        ),
        JobKindSpec(
            JobKind.train_seafeats,
            "Train SeaFeats",
            p.SeaFeatsParams,
            f"{_TRAINING}:run_train_seafeats",
            queue="train",
            gives="learns to map each patch of a photo from your image tags",
            exclusive=True,
            follows=_AFTER_TRAINING,
            card=JobCard(
                "Learns patch maps from the image tags with the feature-similarity loss.",
                "tagged",
                # "active" works on a fresh project: the active SeaFeats, else ImageNet.
                (_EPOCHS, _PATCH, FormField("init", "Start from", _INIT_CHOICES)),
            ),
        ),
        JobKindSpec(
            JobKind.train_seaclip,
            "Train SeaCLIP",
            p.SeaClipParams,
            f"{_TRAINING}:run_train_seaclip",
            queue="train",
            gives=(
                "a second model that learns each patch from CLIP's labels; "
                "with SeaFeats it makes the combined map"
            ),
            exclusive=True,
            follows=_AFTER_TRAINING,
            needs_clip=True,
            card=JobCard(
                "Trains on the latest CLIP pseudo-labels (run those first).",
                "tagged",
                (_EPOCHS, _PATCH),
            ),
        ),
        JobKindSpec(
            JobKind.predict,
            "Predict",
            p.PredictParams,
            "app.flows.predicting:run_predict",
            queue="inference",
            gives="a patch map for every photo, from the model that serves the project",
            card=JobCard(
                "Runs what serves the project on its images and stores a grid for each.",
                "all",
                (FormField("skip_existing", "Skip images already predicted by this model"),),
            ),
            # The batch prediction API's bookkeeping (app.inference).
            internal_inputs=frozenset({"source", "uploads"}),
        ),
        JobKindSpec(
            JobKind.evaluate,
            "Evaluate model",
            p.EvaluateParams,
            "app.flows.evaluation:run_evaluate",
            queue="inference",
        ),
        JobKindSpec(
            JobKind.export,
            "Export",
            p.ExportParams,
            "app.flows.exporting:run_export",
            queue="cpu",
        ),
        JobKindSpec(
            JobKind.train,
            "Train",
            p.TrainRecipeParams,
            "app.flows.recipe:run_recipe",
            # The chain runs its steps in the same worker, so it goes where training runs.
            queue="train",
            exclusive=True,
        ),
    )
}
if set(JOB_KINDS) != set(JobKind):  # a member without a spec is a mistake made here
    raise RuntimeError(f"job kinds without a spec: {sorted(set(JobKind) - set(JOB_KINDS))}")

# The kinds whose job makes or remakes a model, and Train's chain, which runs them.
TRAINING_JOB_KINDS: tuple[str, ...] = tuple(
    s.name for s in JOB_KINDS.values() if s.trains or s.kind is JobKind.train
)


def get_job_kind(name: str) -> JobKindSpec:
    try:
        return JOB_KINDS[name]
    except KeyError:
        raise InvalidParams(
            f"unknown job kind {name!r}; expected one of {', '.join(JOB_KINDS)}"
        ) from None
