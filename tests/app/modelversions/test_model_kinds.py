"""The service reads the library's model-kind registry: its version rows hold exactly the
kinds that are models, and automatic retraining trains the ensemble's members."""

from __future__ import annotations

from app.modelversions.models import ModelKind
from app.retraining.models import DEFAULT_KINDS
from app.retraining.service import TRAIN_KINDS
from app.serving.service import ENSEMBLE_KINDS, KIND_NAMES
from ml.kinds import ENSEMBLE_MEMBERS, list_kinds


def test_version_kinds_are_the_registry_models() -> None:
    assert {k.value for k in ModelKind} == set(list_kinds("bundle") + list_kinds("ensemble"))


def test_service_lists_come_from_the_registry() -> None:
    assert ENSEMBLE_KINDS == ENSEMBLE_MEMBERS == tuple(DEFAULT_KINDS)
    assert TRAIN_KINDS == {"seafeats": "train_seafeats", "seaclip": "train_seaclip"}
    assert KIND_NAMES["seaclip"] == "SeaCLIP" and KIND_NAMES["ensemble"] == "Ensemble"
