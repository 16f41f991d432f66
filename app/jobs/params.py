"""Job request and response bodies; per-kind parameters are validated strictly."""

from __future__ import annotations

import datetime as dt
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from app.deps import BodyId
from app.jobs.models import JobKind
from ml.models import BACKBONES
from ml.options import DEFAULT_BACKBONE, REVIEWED_WEIGHT, SEAFEATS_EPOCHS, SEAFEATS_PATCH_SIZE
from ml.training.config import SimCLRConfig

MAX_IMAGE_IDS = 100_000
# Ids are bounded like database ids: 2**63 is a 422, not a database error.
ImageIds = list[BodyId] | None


class _Params(BaseModel):
    model_config = ConfigDict(extra="forbid")


class PseudoLabelParams(_Params):
    image_ids: ImageIds = Field(default=None, max_length=MAX_IMAGE_IDS)
    patch_size: int = Field(default=224, ge=16, le=1024)
    batch_size: int = Field(default=64, ge=1, le=1024)


class TrainParams(_Params):
    epochs: int = Field(default=10, ge=1, le=1000)
    batch_size: int | None = Field(default=None, ge=1, le=1024)
    lr: float | None = Field(default=None, gt=0, le=1.0)
    patch_size: int = Field(default=64, ge=16, le=1024)
    seed: int = Field(default=0, ge=0, le=2**31 - 1)
    image_ids: ImageIds = Field(default=None, max_length=MAX_IMAGE_IDS)
    backbone: str = Field(
        default=DEFAULT_BACKBONE,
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
        default="active", pattern=r"^(active|auto|imagenet|random|simclr|model:[0-9]{1,9})$"
    )
    threshold: float | None = Field(default=None, ge=-1.0, le=1.0)


class SeaClipParams(ClassifierParams):
    # "active" (fine-tune the project's active SeaCLIP model of this backbone, else as
    # "auto"), "auto" (the backbone's packaged ImageNet weights where it has them, else
    # random), "imagenet", "random" or "model:<id>" (fine-tune a SeaCLIP version).
    init: str = Field(default="active", pattern=r"^(active|auto|imagenet|random|model:[0-9]{1,9})$")
    # The pseudo-label job whose labels to train on; by default the latest succeeded one,
    # or, when there is none, pseudo-labels made by CLIP within this job.
    pseudo_label_job_id: BodyId | None = None


class PredictParams(_Params):
    # Either a list of image ids, or all images of the project (image_ids left out).
    image_ids: ImageIds = Field(default=None, max_length=MAX_IMAGE_IDS)
    # The version to predict with; the project's active model by default.
    model_version_id: BodyId | None = None
    # Skip images that already have a prediction from this version.
    skip_existing: bool = True


class EvaluateParams(_Params):
    model_version_id: BodyId


class ExportParams(_Params):
    format: str = Field(min_length=1, max_length=40, pattern=r"^[a-z0-9_-]+$")
    options: dict[str, Any] = Field(default_factory=dict)


class TrainRecipeParams(_Params):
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


PARAMS: dict[str, type[_Params]] = {
    JobKind.pseudo_label.value: PseudoLabelParams,
    JobKind.pretrain_simclr.value: PretrainParams,
    JobKind.train_seafeats.value: SeaFeatsParams,
    JobKind.train_seaclip.value: SeaClipParams,
    JobKind.predict.value: PredictParams,
    JobKind.evaluate.value: EvaluateParams,
    JobKind.export.value: ExportParams,
    JobKind.train.value: TrainRecipeParams,
}


class JobSubmit(BaseModel):
    model_config = ConfigDict(extra="forbid")

    kind: JobKind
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
    inputs: dict[str, Any]
    result: dict[str, Any] | None
    created_by: int | None
    cancel_requested: bool
    attempts: int
    retry_of: int | None
    worker: str | None


class JobList(BaseModel):
    items: list[JobOut]
    next_before: int | None = None
