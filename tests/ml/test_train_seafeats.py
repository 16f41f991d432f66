"""SeaFeats end to end on tiny synthetic surveys (32 px cells, a few epochs, CPU)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch

from ml.bundle import ModelBundle, load_bundle, save_bundle
from ml.cli import main as cli_main
from ml.errors import SeagrassError, TrainingCancelled
from ml.imageio import find_images
from ml.labels import CellLabel, write_cell_labels
from ml.metrics import classification_report
from ml.models import create_model
from ml.patches import load_whole_image
from ml.synthetic import SyntheticSurvey, make_survey
from ml.training.checkpoint import checkpoint_path_for, load_checkpoint
from ml.training.progress import Progress
from ml.training.seafeats import (
    load_cell_grid,
    load_labelled_images,
    predict_cells,
    train_seafeats,
)
from ml.training.seafeats_labels import extract_cell_features, pseudo_label_cells

BINARY = ("Background", "Strappy")
FOUR = ("Background", "Ferny", "Rounded", "Strappy")
FAST: dict[str, Any] = {"patch_size": 32, "num_threads": 1, "device": "cpu"}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> SyntheticSurvey:
    """Eight images of a 2 x 2 grid: cheap enough to train many times."""
    return make_survey(
        tmp_path_factory.mktemp("tiny"), images=8, rows=2, cols=2, cell_size=(32, 32), seed=3
    )


def _train(survey: SyntheticSurvey, out: Path, **kwargs: Any) -> ModelBundle:
    options: dict[str, Any] = {
        "epochs": 2,
        "lr": 1e-3,
        "batch_size": 4,
        "rows": survey.rows,
        "cols": survey.cols,
        **FAST,
        **kwargs,
    }
    return train_seafeats(survey.root, out=out, **options)


@pytest.mark.slow
def test_beats_the_naive_baseline_on_held_out_images(tmp_path: Path) -> None:
    # Sparse meadows make the naive baseline (every cell gets the image label) poor;
    # SeaFeats must find which cells hold seagrass from image labels alone.
    kwargs: dict[str, Any] = {
        "rows": 3,
        "cols": 4,
        "cell_size": (32, 32),
        "classes": BINARY,
        "seagrass_share": (0.2, 0.5),
    }
    # 32 images: on 16, a model trained on the true cells did not beat the naive
    # baseline on the held-out images either, so the survey could not tell a better
    # pseudo-label rule from a worse one.
    train = make_survey(tmp_path / "train", images=32, seed=11, **kwargs)
    test = make_survey(tmp_path / "test", images=12, seed=12, **kwargs)
    # The default init and template rule; at 32 px cells, per-patch label features keep
    # neighbours out of a cell's feature, and a moderate encoder rate lets features
    # improve without drift.
    bundle = train_seafeats(
        train.root,
        out=tmp_path / "m.pt",
        epochs=8,
        lr=1e-3,
        encoder_lr=1e-4,
        label_features="patch",
        batch_size=8,
        rows=3,
        cols=4,
        seed=0,
        **FAST,
    )

    paths = find_images(test.root)
    truth, _ = load_cell_grid(test.cells_csv, paths, test.root, list(BINARY), 3, 4)
    images = torch.stack([load_whole_image(p, 3, 4, 32) for p in paths])
    predicted = predict_cells(bundle.model, images, 3, 4, torch.device("cpu"))
    image_labels = torch.tensor([BINARY.index(p.parent.name) for p in paths])
    naive = image_labels[:, None, None].expand_as(truth)
    seafeats_f1 = classification_report(truth.flatten(), predicted.flatten(), BINARY).f1
    naive_f1 = classification_report(truth.flatten(), naive.flatten(), BINARY).f1
    assert seafeats_f1 > naive_f1 + 0.05, (seafeats_f1, naive_f1)


def test_bundle_records_provenance_and_loads(tiny: SyntheticSurvey, tmp_path: Path) -> None:
    reports: list[Progress] = []
    out = tmp_path / "m.pt"
    _train(tiny, out, progress=reports.append)
    bundle = load_bundle(out, expected_classes=list(FOUR))
    assert bundle.meta.kind == "seafeats" and bundle.meta.inference_path == "whole"
    assert (bundle.meta.rows, bundle.meta.cols, bundle.meta.patch_size) == (2, 2, 32)
    prov = bundle.meta.provenance
    json.dumps(prov, allow_nan=False)
    assert prov["trained"] and prov["epochs_run"] == 2 and len(prov["history"]) == 2
    assert len(prov["data"]["fingerprint"]) == 64 and prov["data"]["files"] == 8
    assert {"torch", "torchvision", "numpy", "python"} <= set(prov["versions"])
    assert prov["hyperparameters"]["class_weights"] == [1.0, 1.5, 1.2, 1.2]
    assert prov["hyperparameters"]["threshold"] is None
    assert "seagrass_cells_to_background" in prov["history"][0]["pseudo_labels"]
    fractions = [r.fraction for r in reports]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert not checkpoint_path_for(out).exists()  # removed once the bundle is saved


def test_seeded_runs_repeat_exactly(tiny: SyntheticSurvey, tmp_path: Path) -> None:
    first = _train(tiny, tmp_path / "a.pt", epochs=1, seed=5)
    second = _train(tiny, tmp_path / "b.pt", epochs=1, seed=5)
    for key, value in first.model.state_dict().items():
        assert torch.equal(value, second.model.state_dict()[key]), key


def test_interrupted_run_resumes_to_the_full_epoch_count(
    tiny: SyntheticSurvey, tmp_path: Path
) -> None:
    reference = _train(tiny, tmp_path / "ref.pt", epochs=3, seed=1)
    out = tmp_path / "m.pt"
    seen_epochs: list[int] = []

    def cancel_in_second_epoch(progress: Progress) -> None:
        if progress.stage == "seafeats" and progress.epoch == 1 and progress.step == 1:
            # The checkpoint of epoch 1 must be complete and loadable right now.
            seen_epochs.append(load_checkpoint(checkpoint_path_for(out))["epoch"])
            raise TrainingCancelled("stop")

    with pytest.raises(TrainingCancelled):
        _train(tiny, out, epochs=3, seed=1, progress=cancel_in_second_epoch)
    assert seen_epochs == [1] and not out.exists()
    resumed = _train(tiny, out, epochs=3, seed=1, resume=True)
    ref_prov = reference.meta.provenance
    prov = resumed.meta.provenance
    assert prov["epochs_run"] == ref_prov["epochs_run"] == 3
    assert [h["loss"] for h in prov["history"]] == pytest.approx(
        [h["loss"] for h in ref_prov["history"]], rel=1e-4
    )
    for key, value in reference.model.state_dict().items():
        assert torch.allclose(value.float(), resumed.model.state_dict()[key].float(), atol=1e-4)


def test_cell_labels_change_exactly_those_cells(tiny: SyntheticSurvey, tmp_path: Path) -> None:
    classes, data, _ = load_labelled_images(
        tiny.root, classes=None, rows=2, cols=2, patch_size=32, cell_labels=None
    )
    model = create_model(len(classes))
    features = extract_cell_features(model, data.images, 2, 2, torch.device("cpu"))
    plain, _ = pseudo_label_cells(features, data.labels, data.reviewed, 4, threshold=None)
    # Review two cells of the first seagrass image, each with the label it did not get.
    target = int(torch.nonzero(data.labels > 0)[0])
    flips = {
        (0, 0): 0 if plain[target, 0, 0] > 0 else int(data.labels[target]),
        (1, 1): 0 if plain[target, 1, 1] > 0 else int(data.labels[target]),
    }
    rows = [CellLabel(data.keys[target], r, c, classes[label]) for (r, c), label in flips.items()]
    csv_path = write_cell_labels(tmp_path / "reviewed.csv", rows)
    _, reviewed_data, warnings = load_labelled_images(
        tiny.root, classes=None, rows=2, cols=2, patch_size=32, cell_labels=csv_path
    )
    assert not warnings
    mixed, _ = pseudo_label_cells(
        features, reviewed_data.labels, reviewed_data.reviewed, 4, threshold=None
    )
    changed = {tuple(idx) for idx in torch.nonzero(mixed != plain).tolist()}
    assert changed == {(target, r, c) for r, c in flips}
    for (r, c), label in flips.items():
        assert int(mixed[target, r, c]) == label


def test_threshold_on_random_init_reports_collapse(tiny: SyntheticSurvey, tmp_path: Path) -> None:
    messages: list[str] = []
    bundle = _train(
        tiny,
        tmp_path / "m.pt",
        epochs=1,
        threshold=0.6,
        # The trap is a randomly initialised ResNet-18's nearly parallel features.
        init="random",
        backbone="resnet18",
        progress=lambda p: messages.append(p.message),
    )
    prov = bundle.meta.provenance
    assert prov["collapsed"] is True
    assert prov["history"][0]["pseudo_labels"]["seagrass_cells_to_background"] >= 0.95
    assert any("threshold None" in w for w in prov["warnings"])
    assert any(m.startswith("warning: pseudo-labelling collapsed") for m in messages)


def test_validation_metrics_and_fine_tuning(tiny: SyntheticSurvey, tmp_path: Path) -> None:
    base = tmp_path / "base.pt"
    _train(tiny, base, epochs=1)
    tuned = _train(
        tiny,
        tmp_path / "tuned.pt",
        epochs=1,
        resume_from=base,
        validation=(tiny.root, tiny.cells_csv),
    )
    prov = tuned.meta.provenance
    assert prov["hyperparameters"]["augment"] == "strong"
    assert prov["hyperparameters"]["resume_from"] == str(base)
    assert 0.0 <= prov["history"][0]["val_f1"] <= 1.0
    assert tuned.meta.metrics["val_f1"] == prov["history"][0]["val_f1"]
    with pytest.raises(SeagrassError, match="trained for classes"):
        _train(
            tiny,
            tmp_path / "x.pt",
            epochs=1,
            resume_from=base,
            classes=["Background", "Ferny", "Rounded", "Strappy", "Fish"],
        )


def test_init_from_a_bundle_and_from_garbage(tiny: SyntheticSurvey, tmp_path: Path) -> None:
    from ml.bundle import new_bundle

    source = new_bundle("seafeats", list(FOUR), rows=2, cols=2, patch_size=32)
    save_bundle(source, tmp_path / "init.pt")
    bundle = _train(tiny, tmp_path / "m.pt", epochs=1, init=tmp_path / "init.pt")
    assert bundle.meta.provenance["hyperparameters"]["init_kind"] == "bundle:seafeats"
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x00not torch")
    with pytest.raises(SeagrassError, match="not a readable encoder or bundle"):
        _train(tiny, tmp_path / "m.pt", init=garbage)
    with pytest.raises(SeagrassError, match="not found"):
        _train(tiny, tmp_path / "m.pt", init=tmp_path / "missing.pt")
    torch.save({"weight": torch.zeros(3)}, tmp_path / "other.pt")
    with pytest.raises(SeagrassError, match="encoder weights"):
        _train(tiny, tmp_path / "m.pt", init=tmp_path / "other.pt")


def test_a_frozen_encoder_keeps_its_weights_while_the_head_learns(
    tiny: SyntheticSurvey, tmp_path: Path
) -> None:
    base = _train(tiny, tmp_path / "base.pt", epochs=1)
    tuned = _train(
        tiny, tmp_path / "tuned.pt", epochs=2, init=tmp_path / "base.pt", freeze_encoder=True
    )
    assert tuned.meta.provenance["hyperparameters"]["freeze_encoder"] is True
    before, after = base.model.state_dict(), tuned.model.state_dict()
    encoder = [k for k in before if k.startswith("encoder.")]
    head = [k for k in before if k.startswith("head.")]
    assert encoder and head
    # Weights and batch-norm statistics alike: the encoder ran in eval mode.
    assert all(torch.equal(before[k], after[k]) for k in encoder)
    assert any(not torch.equal(before[k], after[k]) for k in head)
    # Unfrozen, the same fine-tune moves the encoder too.
    moved = _train(tiny, tmp_path / "moved.pt", epochs=1, init=tmp_path / "base.pt")
    assert any(not torch.equal(before[k], moved.model.state_dict()[k]) for k in encoder)


def _cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str]:
    code = cli_main(["train", "seafeats", *argv])
    return code, capsys.readouterr().err


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--class-weights", "1,2"], "2 class weights given for 4 classes"),
        (["--class-weights", "1,a,1,1"], "comma-separated numbers"),
        (["--threshold", "high"], "--threshold must be a number"),
        (["--epochs", "0"], "--epochs must be positive"),
        (["--patch-size", "8"], "patch_size must be at least 32"),
        (["--val-images", "x"], "go together"),
        (["--cell-labels", "/nonexistent/cells.csv"], "labels file not found"),
        (["--resume"], "no checkpoint"),
        (["--rows", "0"], "grid must have at least 1 row"),
        (["--device", "tpu"], "device"),
    ],
)
def test_cli_bad_arguments_are_one_line_errors(
    tiny: SyntheticSurvey,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    extra: list[str],
    message: str,
) -> None:
    code, err = _cli(
        capsys,
        "--data",
        str(tiny.root),
        "--out",
        str(tmp_path / "m.pt"),
        "--epochs",
        "1",
        "--patch-size",
        "32",
        "--rows",
        "2",
        "--cols",
        "2",
        *extra,
    )
    assert code == 1
    lines = [line for line in err.splitlines() if "error:" in line]
    assert len(lines) == 1 and message in lines[0], err


def test_cli_bad_data_folders(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = str(tmp_path / "m.pt")
    code, err = _cli(capsys, "--data", str(tmp_path / "missing"), "--out", out)
    assert code == 1 and "data folder not found" in err
    (tmp_path / "empty").mkdir()
    code, err = _cli(capsys, "--data", str(tmp_path / "empty"), "--out", out)
    assert code == 1 and "no class folders" in err
    (tmp_path / "empty" / "Background").mkdir()
    code, err = _cli(capsys, "--data", str(tmp_path / "empty"), "--out", out)
    assert code == 1 and "no images" in err
    (tmp_path / "empty" / "Background" / "bad.png").write_bytes(b"not a png")
    code, err = _cli(capsys, "--data", str(tmp_path / "empty"), "--out", out)
    assert code == 1 and "not an image file" in err


def test_cli_trains_and_writes_a_bundle(
    tiny: SyntheticSurvey, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "m.pt"
    code = cli_main(
        [
            "train",
            "seafeats",
            "--data",
            str(tiny.root),
            "--out",
            str(out),
            "--epochs",
            "1",
            "--patch-size",
            "32",
            "--rows",
            "2",
            "--cols",
            "2",
            "--threads",
            "1",
            "--threshold",
            "0.6",
            # The collapse trap needs a random ResNet-18's nearly parallel features.
            "--init",
            "random",
            "--backbone",
            "resnet18",
            "--class-weights",
            "1,1,1,1",
        ]
    )
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert f"saved {out}" in captured.out
    assert "warning: pseudo-labelling collapsed" in captured.out
    bundle = load_bundle(out)
    assert bundle.meta.provenance["hyperparameters"]["threshold"] == 0.6
    assert bundle.meta.provenance["hyperparameters"]["class_weights"] == [1, 1, 1, 1]
