from pathlib import Path

import pytest
import torch

from ml.bundle import FORMAT_VERSION, load_bundle, new_bundle, save_bundle
from ml.errors import BundleError

CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]


def test_round_trip_keeps_weights_and_metadata(tmp_path: Path) -> None:
    bundle = new_bundle("seafeats", CLASSES, rows=5, cols=8, patch_size=64)
    path = tmp_path / "m.pt"
    digest = save_bundle(bundle, path)
    assert len(digest) == 64
    loaded = load_bundle(path, expected_classes=CLASSES)
    assert loaded.meta.classes == CLASSES
    assert loaded.meta.inference_path == "whole"
    assert loaded.meta.format_version == FORMAT_VERSION
    for key, value in bundle.model.state_dict().items():
        assert torch.equal(value, loaded.model.state_dict()[key])
    assert not list(tmp_path.glob("*.tmp"))


def test_seaclip_defaults_to_the_per_patch_path() -> None:
    assert new_bundle("seaclip", CLASSES).meta.inference_path == "patch"


def test_class_mismatch_is_a_clear_error(tmp_path: Path) -> None:
    save_bundle(new_bundle("seaclip", CLASSES), tmp_path / "m.pt")
    with pytest.raises(BundleError, match="trained for classes"):
        load_bundle(tmp_path / "m.pt", expected_classes=["Background", "Seagrass"])


def test_newer_format_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "m.pt"
    save_bundle(new_bundle("seaclip", CLASSES), path)
    payload = torch.load(path, weights_only=True)
    payload["meta"]["format_version"] = FORMAT_VERSION + 1
    torch.save(payload, path)
    with pytest.raises(BundleError, match="newer"):
        load_bundle(path)


@pytest.mark.parametrize("content", [b"", b"not a model", b"PK\x03\x04truncated"])
def test_corrupt_files_are_refused(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "m.pt"
    path.write_bytes(content)
    with pytest.raises(BundleError, match="not a readable model bundle"):
        load_bundle(path)


def test_missing_file_is_refused(tmp_path: Path) -> None:
    with pytest.raises(BundleError, match="not found"):
        load_bundle(tmp_path / "absent.pt")
