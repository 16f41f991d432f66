"""The model kinds, in one registry that the CLI, the bundle format and the service read.

A kind says what its artefact is (a model bundle, an encoder file, or a combination of
other kinds' bundles), how its bundles predict by default, what it is called for people,
the service's job that trains it, and whether it is an ensemble member. Free of heavy
imports, so ``seagrass --help`` does not load torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ml.errors import SeagrassError

Artefact = Literal["bundle", "encoder", "ensemble"]


@dataclass(frozen=True)
class ModelKindSpec:
    name: str
    title: str
    artefact: Artefact
    description: str
    # The inference path a bundle of this kind uses unless it says otherwise.
    inference_path: str | None = None
    # The service's job kind that trains it.
    job_kind: str | None = None
    # Whether the ensemble combines it.
    ensemble_member: bool = False


MODEL_KINDS_REGISTRY: dict[str, ModelKindSpec] = {
    spec.name: spec
    for spec in (
        ModelKindSpec(
            "seafeats",
            "SeaFeats",
            "bundle",
            "feature-similarity pseudo-labels from image tags, trained on whole images",
            inference_path="whole",
            job_kind="train_seafeats",
            ensemble_member=True,
        ),
        ModelKindSpec(
            "seaclip",
            "SeaCLIP",
            "bundle",
            "trained per patch on CLIP's zero-shot cell labels",
            inference_path="patch",
            job_kind="train_seaclip",
            ensemble_member=True,
        ),
        ModelKindSpec(
            "ensemble",
            "Ensemble",
            "ensemble",
            "SeaFeats and SeaCLIP combined per patch (standardised logits, averaged)",
        ),
        ModelKindSpec(
            "simclr",
            "SimCLR encoder",
            "encoder",
            "a contrastively pretrained encoder, a starting point for SeaFeats",
            job_kind="pretrain_simclr",
        ),
    )
}

# Kinds whose artefact is one model bundle (``ml.bundle``).
BUNDLE_KINDS: tuple[str, ...] = tuple(
    name for name, spec in MODEL_KINDS_REGISTRY.items() if spec.artefact == "bundle"
)
# What the ensemble combines, in the order it lists them.
ENSEMBLE_MEMBERS: tuple[str, ...] = tuple(
    name for name, spec in MODEL_KINDS_REGISTRY.items() if spec.ensemble_member
)


def get_kind(name: str) -> ModelKindSpec:
    try:
        return MODEL_KINDS_REGISTRY[name]
    except KeyError:
        raise SeagrassError(
            f"unknown model kind {name!r}; expected one of {sorted(MODEL_KINDS_REGISTRY)}"
        ) from None


def list_kinds(artefact: Artefact | None = None) -> list[str]:
    """Kind names, optionally only those of one artefact type (as ``timm.list_models``)."""
    return [n for n, s in MODEL_KINDS_REGISTRY.items() if artefact in (None, s.artefact)]


def kind_of_job(job_kind: str) -> ModelKindSpec:
    """The kind a service job trains (e.g. ``train_seafeats`` -> seafeats)."""
    for spec in MODEL_KINDS_REGISTRY.values():
        if spec.job_kind == job_kind:
            return spec
    raise SeagrassError(f"job kind {job_kind!r} trains no model kind")
