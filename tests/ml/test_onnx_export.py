"""ONNX export: onnxruntime on the exported file gives the predictor's cells, and the
documented onnxruntime script (run without torch) reproduces the service's grid."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from ml.bundle import ModelBundle, file_sha256, new_bundle, save_bundle
from ml.cli import main
from ml.ensemble import ensemble_logits
from ml.grid import grid_cells
from ml.imageio import load_image
from ml.onnx_export import (
    INPUT_NAME,
    OnnxExportError,
    adaptive_pool_matrix,
    export_bundle_file,
    export_onnx,
)
from ml.predictor import Predictor, patch_pixels, whole_image_pixels

pytestmark = pytest.mark.timeout(300)

REPO_ROOT = Path(__file__).resolve().parents[2]
# The script a reader copies: the README shows it.
SCRIPT_DOC = REPO_ROOT / "README.md"
CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]
PROB_TOLERANCE = 1e-3


@dataclass
class Exported:
    bundle: ModelBundle
    bundle_path: Path
    onnx_path: Path


# Both kinds, on both backbones; 48 px cells give SeaFeats a feature map (7 x 12 for a
# 5 x 8 grid) that its cells do not divide, where adaptive pooling bins overlap.
CASES = {
    "seafeats-efficientnet": ("seafeats", "efficientnet_lite0", 48, 1),
    "seaclip-resnet18": ("seaclip", "resnet18", 32, 2),
    "seafeats-resnet18": ("seafeats", "resnet18", 32, 3),
    "seaclip-efficientnet": ("seaclip", "efficientnet_lite0", 32, 4),
}


def _as_if_trained(bundle: ModelBundle) -> None:
    """Give every BatchNorm statistics and an affine part of its own, as training does:
    a fresh network's (mean 0, variance 1) would hide mistakes in folding them."""
    with torch.no_grad():
        for module in bundle.model.modules():
            if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
                assert module.running_mean is not None and module.running_var is not None
                module.running_mean.normal_(0.0, 0.1)
                module.running_var.uniform_(0.5, 1.5)
                module.weight.uniform_(0.8, 1.2)
                module.bias.normal_(0.0, 0.05)


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Exported]:
    folder = tmp_path_factory.mktemp("onnx")
    out: dict[str, Exported] = {}
    for name, (kind, backbone, patch_size, seed) in CASES.items():
        torch.manual_seed(seed)
        bundle = new_bundle(kind, CLASSES, patch_size=patch_size, backbone=backbone)
        _as_if_trained(bundle)
        bundle.model.eval()
        bundle_path = folder / f"{name}.pt"
        save_bundle(bundle, bundle_path)
        onnx_path = export_bundle_file(bundle_path, folder / f"{name}.onnx")
        out[name] = Exported(bundle, bundle_path, onnx_path)
    return out


def _session(path: Path) -> ort.InferenceSession:
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


@pytest.mark.parametrize("name", list(CASES))
def test_onnxruntime_matches_the_predictor_on_every_cell(
    exported: dict[str, Exported], name: str, sample_photo: Path
) -> None:
    case = exported[name]
    meta = case.bundle.meta
    predictor = Predictor([case.bundle], precision="fp32", flips=False)  # one graph run
    loaded = predictor.load(sample_photo)
    expected_logits = predictor.model_logits(loaded)[meta.kind]
    expected_probs = ensemble_logits([expected_logits]).numpy()
    assert meta.patch_size is not None
    side = meta.patch_size
    if meta.inference_path == "whole":
        pixels = whole_image_pixels(loaded.image, (meta.cols * side, meta.rows * side))[None]
    else:
        cells = grid_cells(loaded.width, loaded.height, meta.rows, meta.cols)
        pixels = patch_pixels(loaded.image, cells, (loaded.width, loaded.height), side)
    logits, probs = _session(case.onnx_path).run(None, {INPUT_NAME: np.ascontiguousarray(pixels)})
    assert logits.shape == probs.shape == (meta.rows * meta.cols, len(CLASSES))
    assert (probs.argmax(axis=1) == expected_probs.argmax(axis=1)).all()
    assert np.abs(probs - expected_probs).max() < PROB_TOLERANCE
    assert np.abs(logits - expected_logits.numpy()).max() < 1e-3


def test_metadata_names_grid_input_normalisation_and_classes(
    exported: dict[str, Exported],
) -> None:
    case = exported["seafeats-efficientnet"]
    session = _session(case.onnx_path)
    raw = session.get_modelmeta().custom_metadata_map
    meta = {key: json.loads(value) for key, value in raw.items()}
    assert meta["format"] == "seagrass-onnx" and meta["kind"] == "seafeats"
    assert meta["classes"] == CLASSES
    assert (meta["rows"], meta["cols"], meta["patch_size"]) == (5, 8, 48)
    assert meta["input_size"] == [5 * 48, 8 * 48]
    assert meta["inference_path"] == "whole"
    assert meta["mean"] == [0.485, 0.456, 0.406] and meta["std"] == [0.229, 0.224, 0.225]
    assert meta["backbone"] == "efficientnet_lite0" and meta["trained"] is False
    assert meta["bundle_sha256"] == file_sha256(case.bundle_path)
    (inp,) = session.get_inputs()
    assert inp.name == INPUT_NAME and inp.type == "tensor(uint8)"
    assert inp.shape[1:] == [240, 384, 3]
    onnx.checker.check_model(onnx.load(str(case.onnx_path)))


def test_whole_path_takes_several_images_in_one_batch(exported: dict[str, Exported]) -> None:
    case = exported["seafeats-resnet18"]
    session = _session(case.onnx_path)
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (2, 160, 256, 3), dtype=np.uint8)
    both = session.run(["logits"], {INPUT_NAME: images})[0]
    first = session.run(["logits"], {INPUT_NAME: images[:1]})[0]
    assert both.shape == (80, 4)
    assert np.allclose(both[:40], first, atol=1e-5)


@pytest.mark.parametrize(("size", "bins"), [(7, 5), (12, 8), (10, 5), (3, 3), (2, 5)])
def test_pool_matrix_is_adaptive_average_pooling(size: int, bins: int) -> None:
    values = torch.randn(1, 4, size, size + 1)
    rows, cols = adaptive_pool_matrix(size, bins), adaptive_pool_matrix(size + 1, bins + 1)
    pooled = rows @ values @ cols.T
    expected = F.adaptive_avg_pool2d(values, (bins, bins + 1))
    assert torch.allclose(pooled, expected, atol=1e-6)


def test_native_resolution_bundles_are_refused_with_a_reason(tmp_path: Path) -> None:
    bundle = new_bundle("seafeats", CLASSES, patch_size=None)
    with pytest.raises(OnnxExportError, match="native resolution"):
        export_onnx(bundle, tmp_path / "native.onnx")
    assert not (tmp_path / "native.onnx").exists()


# --- the documented script -------------------------------------------------------


def documented_script(doc: Path = SCRIPT_DOC) -> str:
    """The fenced Python block of ``doc`` that imports onnxruntime."""
    blocks = re.findall(r"```python\n(.*?)```", doc.read_text(encoding="utf-8"), re.S)
    scripts = [block for block in blocks if "import onnxruntime" in block]
    assert len(scripts) == 1, f"{doc} should hold one onnxruntime script, found {len(scripts)}"
    return scripts[0]


def _run_script(script: Path, model: Path, image: Path) -> list[tuple[int, int, str, list[float]]]:
    # torch is made unimportable: the script must run on onnxruntime, numpy and Pillow.
    runner = textwrap.dedent(
        """
        import runpy, sys
        sys.modules["torch"] = None
        sys.argv = [sys.argv[1], *sys.argv[2:]]
        runpy.run_path(sys.argv[0], run_name="__main__")
        """
    )
    result = subprocess.run(
        [sys.executable, "-c", runner, str(script), str(model), str(image)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    cells = []
    for line in result.stdout.splitlines():
        row, col, label, *probs = line.split()
        cells.append((int(row), int(col), label, [float(p) for p in probs]))
    return cells


@pytest.fixture(scope="module")
def photos(tmp_path_factory: pytest.TempPathFactory, sample_photo: Path) -> list[Path]:
    """The real JPEG (decoded at reduced scale), a large PNG (shrunk by a whole factor
    before the resize) and an odd-sized small PNG (no reduction, uneven cells)."""
    folder = tmp_path_factory.mktemp("photos")
    image = load_image(sample_photo).image
    big, small = folder / "big.png", folder / "small.png"
    image.save(big)
    image.resize((333, 197), Image.Resampling.BILINEAR).save(small)
    return [sample_photo, big, small]


@pytest.mark.parametrize("name", ["seafeats-efficientnet", "seaclip-resnet18"])
def test_documented_script_reproduces_the_service_grid(
    exported: dict[str, Exported], photos: list[Path], name: str, tmp_path: Path
) -> None:
    script = tmp_path / "grid.py"
    script.write_text(documented_script(), encoding="utf-8")
    case = exported[name]
    predictor = Predictor([case.bundle], precision="fp32")
    for photo in photos:
        cells = _run_script(script, case.onnx_path, photo)
        expected = predictor.predict(photo)
        assert [(row, col) for row, col, _, _ in cells] == [(c.row, c.col) for c in expected.cells]
        labels = [CLASSES[int(i)] for i in expected.probs.argmax(axis=1)]
        assert [label for _, _, label, _ in cells] == labels, photo.name
        probs = np.array([p for _, _, _, p in cells])
        assert np.abs(probs - expected.probs).max() < PROB_TOLERANCE, photo.name


# --- the command line --------------------------------------------------------------


def test_cli_writes_the_file_and_reports_bad_input(
    exported: dict[str, Exported], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    case = exported["seaclip-resnet18"]
    out = tmp_path / "nested" / "model.onnx"
    assert main(["export-onnx", "--model", str(case.bundle_path), "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    logits = _session(out).run(["logits"], {INPUT_NAME: np.zeros((3, 32, 32, 3), np.uint8)})[0]
    assert logits.shape == (3, 4)

    missing = tmp_path / "missing.pt"
    assert main(["export-onnx", "--model", str(missing), "--out", str(out)]) == 1
    assert "model file not found" in capsys.readouterr().err

    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a bundle at all")
    assert main(["export-onnx", "--model", str(garbage), "--out", str(tmp_path / "g.onnx")]) == 1
    assert "not a readable model bundle" in capsys.readouterr().err
    assert not (tmp_path / "g.onnx").exists()

    assert main(["export-onnx", "--model", str(case.bundle_path), "--out", str(tmp_path)]) == 1
    assert "is a folder" in capsys.readouterr().err
    assert not list(tmp_path.glob(".*.tmp"))
