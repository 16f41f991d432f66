"""The library's public face: ``import ml`` names, the model-kind registry every entry
point reads, the trainers' typed configs and their errors, which name parameters."""

from __future__ import annotations

import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import ml
from ml.bundle import BundleMeta, load_bundle
from ml.errors import BundleError, SeagrassError
from ml.kinds import BUNDLE_KINDS, ENSEMBLE_MEMBERS, get_kind, kind_of_job, list_kinds
from ml.models import BACKBONES
from ml.options import AUGMENTATIONS, BACKBONE_NAMES, DEFAULT_BACKBONE
from ml.training.config import ConfigError, SeaClipConfig, SeaFeatsConfig, SimCLRConfig


def test_every_public_name_resolves_and_import_ml_loads_no_torch() -> None:
    assert all(getattr(ml, name) is not None for name in ml.__all__)
    code = "import sys, ml; print('torch' in sys.modules, 'fastapi' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = ml.nope  # type: ignore[attr-defined]


def test_no_public_name_is_also_a_submodule() -> None:
    # Importing a submodule binds its name on the package, so a function exported under
    # the same name (ml.predict) would turn into that module once anything imported it.
    submodules = {info.name for info in pkgutil.iter_modules(ml.__path__)}
    assert not submodules & set(ml.__all__)


def test_the_kind_registry_is_what_bundles_the_cli_and_the_service_accept() -> None:
    assert BUNDLE_KINDS == ("seafeats", "seaclip") == ENSEMBLE_MEMBERS
    assert set(list_kinds()) == {"seafeats", "seaclip", "ensemble", "simclr"}
    assert list_kinds("encoder") == ["simclr"]
    assert kind_of_job("train_seaclip").name == "seaclip"
    assert get_kind("seafeats").inference_path == "whole"
    with pytest.raises(SeagrassError, match="unknown model kind 'vgg'"):
        get_kind("vgg")
    meta = BundleMeta("ensemble", ["Background", "Strappy"], 2, 2, 64, "patch")
    with pytest.raises(BundleError, match="unknown model kind 'ensemble'"):
        meta.validate()


def test_backbone_names_for_parsers_match_the_registry() -> None:
    assert sorted(BACKBONE_NAMES) == sorted(BACKBONES) == ml.list_backbones()
    assert DEFAULT_BACKBONE in BACKBONES


def test_create_model_gives_a_ready_bundle_of_each_kind(tmp_path: Path) -> None:
    bundle = ml.create_model("seaclip", ["Background", "Strappy"], rows=2, cols=3)
    assert bundle.meta.kind == "seaclip" and bundle.meta.inference_path == "patch"
    assert bundle.meta.backbone == DEFAULT_BACKBONE and bundle.model.num_classes == 2
    ml.save_bundle(bundle, tmp_path / "m.pt")
    assert load_bundle(tmp_path / "m.pt").meta.rows == 2
    resnet = ml.create_model("seafeats", backbone="resnet18", pretrained=None)
    assert resnet.meta.backbone == "resnet18" and resnet.meta.inference_path == "whole"
    with pytest.raises(SeagrassError, match="not one model"):
        ml.create_model("ensemble")
    with pytest.raises(SeagrassError, match="not trained alone"):
        ml.train("ensemble", tmp_path, out=tmp_path / "e.pt")


@pytest.mark.parametrize(
    ("config", "fields", "message"),
    [
        (SeaFeatsConfig, {"patch_size": 8}, "patch_size must be at least 32 px, got 8"),
        (SeaFeatsConfig, {"lr": 0.0}, "lr must be a positive number"),
        (SeaFeatsConfig, {"epochs": 0}, "epochs must be at least 1"),
        (SeaFeatsConfig, {"threshold": 2.0}, "threshold is a cosine similarity"),
        (SeaFeatsConfig, {"label_features": "both"}, "label_features must be whole or patch"),
        (SeaFeatsConfig, {"backbone": "vgg"}, "backbone must be one of"),
        (SeaFeatsConfig, {"rows": 0}, "rows, cols:"),
        (SeaClipConfig, {"augment": "flips"}, "augment must be one of none, flip, cast, strong"),
        (SeaClipConfig, {"reviewed_weight": float("inf")}, "reviewed_weight must be a positive"),
        (SimCLRConfig, {"batch_size": 1}, "batch_size must be at least 2"),
        (SimCLRConfig, {"temperature": -1.0}, "temperature must be a positive number"),
    ],
)
def test_configs_refuse_bad_settings_by_field_name(
    config: type, fields: dict[str, object], message: str
) -> None:
    with pytest.raises(ConfigError, match=message.replace("(", r"\(")):
        config(**fields)


def test_one_augmentation_spelling_for_every_trainer() -> None:
    assert AUGMENTATIONS == ("none", "flip", "cast", "strong")
    assert SeaClipConfig().augmentation() == "flip"
    assert SeaFeatsConfig().augmentation() == "flip"
    assert SeaFeatsConfig(resume_from="base.pt").augmentation() == "strong"
    assert SeaFeatsConfig(augment="none").augmentation() == "none"


def test_trainer_options_override_the_config_and_unknown_ones_are_named(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"unknown SeaFeatsConfig field\(s\) \['epoch'\]"):
        ml.train_seafeats(tmp_path, out=tmp_path / "m.pt", epoch=3)
    with pytest.raises(ConfigError, match="epochs must be at least 1"):
        ml.train_seafeats(tmp_path, out=tmp_path / "m.pt", config=SeaFeatsConfig(), epochs=0)
    with pytest.raises(ConfigError, match="config must be a SeaClipConfig"):
        ml.train_seaclip(
            tmp_path, pseudo_labels=tmp_path / "p.csv", out=tmp_path / "m.pt", config=SimCLRConfig()
        )
