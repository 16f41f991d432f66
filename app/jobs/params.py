"""Each job kind's parameters: strict (unknown keys refused) and bounded (every string,
list and number has a limit), so a job's inputs stay small whoever sends them. The
job-kind registry (``app.jobs.kinds``) names the model of each kind; the same model
checks the API's request, the worker's job before it runs, and is served to the UI."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from app.deps import BodyId
from ml.models import BACKBONES
from ml.options import DEFAULT_BACKBONE, REVIEWED_WEIGHT, SEAFEATS_EPOCHS, SEAFEATS_PATCH_SIZE
from ml.training.config import SimCLRConfig

MAX_IMAGE_IDS = 100_000
# Names and choices (a backbone, an export format, an init): short words.
MAX_NAME_CHARS = 40
# Ids are bounded like database ids: 2**63 is a 422, not a database error.
ImageIds = list[BodyId] | None


class JobParams(BaseModel):
    """Base of every kind's parameters."""

    model_config = ConfigDict(extra="forbid")


def describe_invalid(
    exc: ValidationError,
    prefix: str = "params",
    unknown: str = "unknown parameter; this job kind takes no such key",
) -> str:
    """The first problem as "params.<field>: <what is wrong, with its bound>"."""
    first = exc.errors()[0]
    where = ".".join(str(part) for part in (prefix, *first.get("loc", ())))
    if first.get("type") == "extra_forbidden":
        return f"{where}: {unknown}"
    return f"{where}: {first.get('msg')}"


class PseudoLabelParams(JobParams):
    image_ids: ImageIds = Field(default=None, max_length=MAX_IMAGE_IDS)
    patch_size: int = Field(default=224, ge=16, le=1024)
    batch_size: int = Field(default=64, ge=1, le=1024)


class TrainParams(JobParams):
    epochs: int = Field(default=10, ge=1, le=1000)
    batch_size: int | None = Field(default=None, ge=1, le=1024)
    lr: float | None = Field(default=None, gt=0, le=1.0)
    patch_size: int = Field(default=64, ge=16, le=1024)
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    image_ids: ImageIds = Field(default=None, max_length=MAX_IMAGE_IDS)
    backbone: str = Field(
        default=DEFAULT_BACKBONE,
        max_length=MAX_NAME_CHARS,
        description=f"the encoder network, one of {sorted(BACKBONES)}",
    )

    @field_validator("backbone")
    @classmethod
    def _known_backbone(cls, value: str) -> str:
        if value not in BACKBONES:
            raise ValueError(f"unknown backbone {value!r}; expected one of {sorted(BACKBONES)}")
        return value


class PretrainParams(TrainParams):
    crop_size: int | None = Field(default=None, ge=8, le=1024)
    colour_jitter: float = Field(
        default=SimCLRConfig.colour_jitter,
        ge=0.0,
        le=1.0,
        description="colour jitter strength of SimCLR's views (0 turns it off)",
    )


class ClassifierParams(TrainParams):
    reviewed_weight: float = Field(
        default=REVIEWED_WEIGHT,
        ge=1.0,
        le=100.0,
        description="how many pseudo-labelled cells one reviewed cell counts for in the loss",
    )


class SeaFeatsParams(ClassifierParams):
    # The library's measured defaults, so the CLI, the jobs and Train agree.
    epochs: int = Field(default=SEAFEATS_EPOCHS, ge=1, le=1000)
    patch_size: int = Field(default=SEAFEATS_PATCH_SIZE, ge=16, le=1024)
    # "active" (fine-tune the project's active SeaFeats model of this backbone, else as
    # "auto"), "auto" (the backbone's packaged ImageNet weights where it has them, else
    # the project's latest SimCLR encoder of this backbone, else random), "imagenet",
    # "random", "simclr" (the latest SimCLR encoder of this backbone; Train pretrains
    # one first when there is none) or "model:<id>" (fine-tune a SeaFeats version).
    init: str = Field(
        default="active",
        max_length=MAX_NAME_CHARS,
        pattern=r"^(active|auto|imagenet|random|simclr|model:[0-9]{1,9})$",
    )
    threshold: float | None = Field(default=None, ge=-1.0, le=1.0)
    freeze_encoder: bool = Field(
        default=False,
        description="train the head alone, the encoder as it starts (a quick fine-tune)",
    )


class SeaClipParams(ClassifierParams):
    # "active" (fine-tune the project's active SeaCLIP model of this backbone, else as
    # "auto"), "auto" (the backbone's packaged ImageNet weights where it has them, else
    # random), "imagenet", "random" or "model:<id>" (fine-tune a SeaCLIP version).
    init: str = Field(
        default="active",
        max_length=MAX_NAME_CHARS,
        pattern=r"^(active|auto|imagenet|random|model:[0-9]{1,9})$",
    )
    # The pseudo-label job whose labels to train on; by default the latest succeeded one,
    # or, when there is none, pseudo-labels made by CLIP within this job.
    pseudo_label_job_id: BodyId | None = None


class PredictParams(JobParams):
    # Either a list of image ids, or all images of the project (image_ids left out).
    image_ids: ImageIds = Field(default=None, max_length=MAX_IMAGE_IDS)
    # The version to predict with; the project's active model by default.
    model_version_id: BodyId | None = None
    # Skip images that already have a prediction from this version.
    skip_existing: bool = True


class EvaluateParams(JobParams):
    model_version_id: BodyId


class ExportOptions(JobParams):
    """No format takes options yet; the key stays so jobs stored with ``{}`` still run."""


class ExportParams(JobParams):
    format: str = Field(min_length=1, max_length=MAX_NAME_CHARS, pattern=r"^[a-z0-9_-]+$")
    options: ExportOptions = Field(default_factory=ExportOptions)


class TrainRecipeParams(JobParams):
    """The One Train chain: each step's parameters (their own defaults otherwise).
    Images are chosen by the recipe (every tagged image except the held-out ones)."""

    # SimCLR pretrains SeaFeats' encoder: it runs only when SeaFeats starts from one
    # (``seafeats.init`` "simclr", or a backbone without packaged ImageNet weights) and
    # the project has none of that backbone yet, always for SeaFeats' backbone.
    simclr: PretrainParams = Field(default_factory=PretrainParams)
    pseudo_label: PseudoLabelParams = Field(default_factory=PseudoLabelParams)
    seafeats: SeaFeatsParams = Field(default_factory=SeaFeatsParams)
    seaclip: SeaClipParams = Field(default_factory=SeaClipParams)

    @model_validator(mode="after")
    def _one_encoder(self) -> TrainRecipeParams:
        if "backbone" in self.simclr.model_fields_set:
            if self.simclr.backbone != self.seafeats.backbone:
                raise ValueError(
                    f"simclr.backbone {self.simclr.backbone!r} differs from seafeats.backbone "
                    f"{self.seafeats.backbone!r}: SimCLR pretrains SeaFeats' encoder"
                )
        else:
            self.simclr.backbone = self.seafeats.backbone
        return self
