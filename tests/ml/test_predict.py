import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from ml.bundle import ModelBundle, new_bundle
from ml.ensemble import ensemble_logits
from ml.errors import BundleError, GridError, ImageError, SeagrassError
from ml.imageio import LoadedImage, load_image
from ml.predictor import Predictor, patch_pixels

CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]


def _bundle(kind: str, seed: int, patch_size: int | None = 32, **kwargs: object) -> ModelBundle:
    torch.manual_seed(seed)
    bundle = new_bundle(kind, CLASSES, patch_size=patch_size, **kwargs)  # type: ignore[arg-type]
    bundle.model.eval()
    return bundle


def _normalise(pixels: np.ndarray, bundle: ModelBundle) -> torch.Tensor:
    x = torch.from_numpy(pixels.astype(np.float32) / 255.0).permute(0, 3, 1, 2)
    mean = torch.tensor(bundle.meta.mean).view(1, 3, 1, 1)
    std = torch.tensor(bundle.meta.std).view(1, 3, 1, 1)
    return (x - mean) / std


def _assert_covers(prediction_cells: list, width: int, height: int) -> None:
    covered = np.zeros((height, width), dtype=int)
    for cell in prediction_cells:
        covered[cell.y : cell.y + cell.h, cell.x : cell.x + cell.w] += 1
    assert (covered == 1).all()


@pytest.mark.parametrize("kind", ["seafeats", "seaclip"])
def test_real_photo_gives_40_patches_covering_it(sample_photo: Path, kind: str) -> None:
    bundle = _bundle(kind, 0)
    prediction = Predictor([bundle], precision="fp32").predict(sample_photo)
    assert (prediction.width, prediction.height) == (904, 470)
    assert (prediction.rows, prediction.cols) == (5, 8)
    assert len(prediction.cells) == 40 and prediction.probs.shape == (40, 4)
    assert [(c.row, c.col) for c in prediction.cells] == [
        (r, c) for r in range(5) for c in range(8)
    ]
    _assert_covers(prediction.cells, 904, 470)
    assert np.allclose(prediction.probs.sum(axis=1), 1.0, atol=1e-5)
    assert prediction.image == str(sample_photo)
    assert list(prediction.model_probs) == [kind]


def test_whole_path_is_one_pass_pooled_per_cell(sample_photo: Path) -> None:
    bundle = _bundle("seafeats", 1, patch_size=32)
    predictor = Predictor([bundle], precision="fp32", flips=False)
    loaded = load_image(sample_photo)  # full decode: the predictor must resize itself
    logits = predictor.model_logits(loaded)["seafeats"]
    resized = np.asarray(loaded.image.resize((8 * 32, 5 * 32), Image.Resampling.BILINEAR))
    with torch.no_grad():
        expected = bundle.model.forward_grid(_normalise(resized[None], bundle), 5, 8)
    assert torch.allclose(logits, expected.reshape(40, 4), atol=1e-4)


def test_flips_average_the_mirrored_photos_cell_by_cell(sample_photo: Path) -> None:
    bundle = _bundle("seafeats", 1, patch_size=32)
    loaded = load_image(sample_photo)
    logits = Predictor([bundle], precision="fp32", flips=True).model_logits(loaded)["seafeats"]
    resized = np.asarray(loaded.image.resize((8 * 32, 5 * 32), Image.Resampling.BILINEAR))
    batch = _normalise(resized[None], bundle)
    with torch.no_grad():
        plain = bundle.model.forward_grid(batch, 5, 8)
        # A mirrored photo's grid is mirrored too: turn it back before averaging.
        across = bundle.model.forward_grid(batch.flip(-1), 5, 8).flip(2)
        upside = bundle.model.forward_grid(batch.flip(-2), 5, 8).flip(1)
    expected = ((plain + across + upside) / 3).reshape(40, 4)
    assert torch.allclose(logits, expected, atol=1e-4)
    assert not torch.allclose(logits, plain.reshape(40, 4), atol=1e-3)


def test_patch_path_classifies_each_cell_alone(sample_photo: Path) -> None:
    bundle = _bundle("seaclip", 2, patch_size=48)
    loaded = load_image(sample_photo)
    image = loaded.image
    for flips in (False, True):
        # 40 cells: 3 chunks
        predictor = Predictor([bundle], precision="fp32", max_batch=16, flips=flips)
        logits = predictor.model_logits(loaded)["seaclip"]
        with torch.no_grad():
            for index in (0, 17, 39):
                cell = predictor_cells(loaded)[index]
                box = cell.box()
                crop = np.asarray(image.resize((48, 48), Image.Resampling.BILINEAR, box=box))
                views = [crop, crop[:, ::-1], crop[::-1]] if flips else [crop]
                outputs = [bundle.model(_normalise(v[None].copy(), bundle))[0] for v in views]
                expected = torch.stack(outputs).mean(0)
                assert torch.allclose(logits[index], expected, atol=1e-4)


def predictor_cells(loaded: LoadedImage) -> list:
    from ml.grid import grid_cells

    return grid_cells(loaded.width, loaded.height, 5, 8)


def test_native_patches_of_uneven_cells_are_resized_to_the_largest() -> None:
    image = Image.new("RGB", (67, 41), (40, 90, 120))
    cells = predictor_cells(LoadedImage(image, 67, 41))
    crops = patch_pixels(image, cells, (67, 41), None)
    assert crops.shape == (40, 9, 9, 3)  # 67 = 3 x 9 + 5 x 8, 41 = 9 + 4 x 8
    prediction = Predictor([_bundle("seaclip", 3, patch_size=None)]).predict(
        LoadedImage(image, 67, 41), name="tiny"
    )
    assert prediction.probs.shape == (40, 4) and prediction.image == "tiny"


def test_ensemble_of_two_models_on_their_own_paths(sample_photo: Path) -> None:
    feats, clip = _bundle("seafeats", 4), _bundle("seaclip", 5)
    predictor = Predictor([feats, clip], precision="fp32")
    loaded = predictor.load(sample_photo)
    prediction = predictor.predict(loaded)
    logits = predictor.model_logits(loaded)
    assert list(logits) == ["seafeats", "seaclip"]
    expected = ensemble_logits([logits["seafeats"], logits["seaclip"]]).numpy()
    assert np.allclose(prediction.probs, expected, atol=1e-6)
    assert set(prediction.model_probs) == {"seafeats", "seaclip"}
    for probs in prediction.model_probs.values():
        assert np.allclose(probs.sum(axis=1), 1.0, atol=1e-5)
    # the ensemble is not simply one of its members
    assert not np.allclose(prediction.probs, prediction.model_probs["seafeats"], atol=1e-3)


def test_duplicate_kinds_get_distinct_names() -> None:
    predictor = Predictor([_bundle("seafeats", 6), _bundle("seafeats", 7)])
    assert predictor.model_names == ["seafeats", "seafeats-2"]


def test_bf16_is_within_002_of_fp32(sample_photo: Path) -> None:
    bundles = [_bundle("seafeats", 8, patch_size=64), _bundle("seaclip", 9, patch_size=64)]
    loaded = load_image(sample_photo)
    fp32 = Predictor(bundles, precision="fp32").predict(loaded)
    bf16_predictor = Predictor(bundles, precision="bf16")
    bf16 = bf16_predictor.predict(loaded)
    assert bf16_predictor.variants_used() == {"bf16-channels_last"}
    assert np.abs(bf16.probs - fp32.probs).max() < 0.02
    for name in fp32.model_probs:
        assert np.abs(bf16.model_probs[name] - fp32.model_probs[name]).max() < 0.02


def test_compiled_matches_eager(sample_photo: Path) -> None:
    bundle = _bundle("seafeats", 10, patch_size=32)
    loaded = load_image(sample_photo)
    eager = Predictor([bundle], precision="fp32").predict(loaded)
    compiled = Predictor([bundle], precision="bf16", compile=True)
    first = compiled.predict(loaded)
    again = compiled.predict(loaded)  # reuses the cached graph
    assert np.abs(first.probs - eager.probs).max() < 0.02
    assert np.array_equal(first.probs, again.probs)


def test_reduced_decode_when_models_need_less(sample_photo: Path) -> None:
    predictor = Predictor([_bundle("seafeats", 11, patch_size=32)])
    assert predictor.decode_size() == (256, 160)
    loaded = predictor.load(sample_photo)
    assert (loaded.width, loaded.height) == (904, 470)
    assert loaded.image.width < 904  # JPEG draft decode
    prediction = predictor.predict(loaded)
    assert (prediction.width, prediction.height) == (904, 470)
    assert prediction.cells[-1].x + prediction.cells[-1].w == 904
    native = Predictor([_bundle("seafeats", 11, patch_size=None)])
    assert native.decode_size() is None


def test_grid_override_and_sources(sample_photo: Path) -> None:
    predictor = Predictor([_bundle("seaclip", 12)], rows=2, cols=3)
    from_path = predictor.predict(sample_photo)
    from_bytes = predictor.predict(sample_photo.read_bytes(), name="upload.jpg")
    assert from_path.probs.shape == (6, 4)
    assert from_bytes.image == "upload.jpg"
    assert np.allclose(from_path.probs, from_bytes.probs, atol=1e-6)


def test_predict_many_reports_bad_inputs_and_continues(sample_photo: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad.jpg"
    bad.write_text("not a photo")
    tiny = io.BytesIO()
    Image.new("RGB", (4, 3)).save(tiny, format="PNG")
    errors: list[str] = []
    predictor = Predictor([_bundle("seafeats", 13)])
    results = list(
        predictor.predict_many(
            [bad, sample_photo, tiny.getvalue()], on_error=lambda s, e: errors.append(str(e))
        )
    )
    assert [r.name for r in results] == [str(sample_photo)]
    assert results[0].loaded.width == 904
    assert len(errors) == 2
    assert "not an image file" in errors[0]
    assert "smaller than the 5 x 8 grid" in errors[1]
    with pytest.raises(ImageError):
        list(predictor.predict_many([bad]))


def test_bad_configuration_is_refused() -> None:
    feats = _bundle("seafeats", 14)
    other = new_bundle("seaclip", ["Background", "Seagrass"], patch_size=32)
    with pytest.raises(BundleError, match="share one class list"):
        Predictor([feats, other])
    with pytest.raises(BundleError, match="at least one"):
        Predictor([])
    with pytest.raises(GridError, match="at least 1 row"):
        Predictor([feats], rows=0)
    with pytest.raises(GridError, match="patch size"):
        Predictor([feats], patch_size=8)
    with pytest.raises(SeagrassError, match="precision"):
        Predictor([feats], precision="fp8")  # type: ignore[arg-type]
    if not torch.cuda.is_available():
        with pytest.raises(SeagrassError, match="CUDA is not available"):
            Predictor([feats], device="cuda")
    with pytest.raises(SeagrassError, match="unknown device"):
        Predictor([feats], device="tpu:banana")


def test_prediction_json_is_design_section_4_and_round_trips(sample_photo: Path) -> None:
    from ml.image_prediction import ImagePrediction

    prediction = Predictor([_bundle("seaclip", 15)]).predict(sample_photo, name="a.jpg")
    data = prediction.to_json()
    assert list(data) == [
        "image",
        "width",
        "height",
        "rows",
        "cols",
        "classes",
        "patches",
        "novelty",
    ]
    assert data["image"] == "a.jpg" and data["classes"] == CLASSES
    # An untrained bundle keeps no summary of training photos: its novelty is unknown.
    assert data["novelty"]["status"] == "unknown"
    first = data["patches"][0]
    assert list(first) == ["row", "col", "x", "y", "w", "h", "label", "probs"]
    assert first["label"] == CLASSES[int(np.argmax(first["probs"]))]
    back = ImagePrediction.from_json(data)
    assert back.cells == prediction.cells
    assert np.allclose(back.probs, prediction.probs, atol=1e-6)
    assert np.array_equal(back.labels, prediction.labels)
    assert back.novelty == data["novelty"]
    broken = dict(data, rows=4)
    with pytest.raises(SeagrassError):
        ImagePrediction.from_json(broken)
    with pytest.raises(SeagrassError, match="not a valid prediction record"):
        ImagePrediction.from_json({"image": "x"})
    ragged = json.loads(json.dumps(data))
    ragged["patches"][3]["probs"] = [1.0]
    with pytest.raises(SeagrassError):
        ImagePrediction.from_json(ragged)
    assert ImagePrediction.from_json(json.loads(json.dumps(data))).classes == CLASSES


def test_failed_compile_falls_back_to_eager(
    sample_photo: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def broken_compile(module: object, **kwargs: object) -> object:
        def run(*args: object) -> object:
            raise RuntimeError("no C compiler")

        return run

    bundle = _bundle("seaclip", 16)
    loaded = load_image(sample_photo)
    eager = Predictor([bundle], precision="fp32").predict(loaded)
    monkeypatch.setattr(torch, "compile", broken_compile)
    predictor = Predictor([bundle], precision="fp32", compile=True)
    with pytest.warns(RuntimeWarning, match="running uncompiled"):
        result = predictor.predict(loaded)
    assert not predictor.compile
    assert np.allclose(result.probs, eager.probs, atol=1e-5)
