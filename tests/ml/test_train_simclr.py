"""SimCLR pretext training and the batched augmentation it uses."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

from ml.augment import (
    colour_jitter,
    flip_grid,
    gaussian_blur,
    random_resized_crop,
    simclr_views,
    strong_whole_image,
)
from ml.cli import main as cli_main
from ml.errors import SeagrassError, TrainingCancelled
from ml.models import create_model, load_encoder_weights
from ml.synthetic import SyntheticSurvey, make_survey
from ml.training.checkpoint import checkpoint_path_for, load_checkpoint
from ml.training.config import ConfigError, SimCLRConfig
from ml.training.progress import Progress
from ml.training.simclr import train_simclr

FAST: dict[str, Any] = {
    "patch_size": 32,
    "rows": 2,
    "cols": 2,
    "batch_size": 8,
    "num_threads": 1,
    "device": "cpu",
}


@pytest.fixture(scope="module")
def survey(tmp_path_factory: pytest.TempPathFactory) -> SyntheticSurvey:
    return make_survey(
        tmp_path_factory.mktemp("simclr"), images=4, rows=2, cols=2, cell_size=(32, 32), seed=4
    )


def test_views_keep_shape_and_range_and_differ() -> None:
    torch.manual_seed(0)
    patches = torch.rand(6, 3, 40, 40)
    first, second = simclr_views(patches, 32), simclr_views(patches, 32)
    assert first.shape == (6, 3, 32, 32)
    assert float(first.min()) >= 0.0 and float(first.max()) <= 1.0
    assert not torch.allclose(first, second)


def test_colour_jitter_strength_is_a_setting() -> None:
    torch.manual_seed(0)
    grey = torch.full((8, 3, 40, 40), 0.5)
    # Crops, flips and blur leave a constant patch as it is; only the jitter changes it.
    assert torch.allclose(simclr_views(grey, 32, jitter=0.0), torch.full((8, 3, 32, 32), 0.5))
    assert not torch.allclose(simclr_views(grey, 32, jitter=0.8), torch.full((8, 3, 32, 32), 0.5))
    with pytest.raises(ConfigError, match="colour_jitter"):
        SimCLRConfig(colour_jitter=1.5)


def test_full_crop_of_a_constant_image_is_that_image() -> None:
    image = torch.full((2, 3, 16, 16), 0.25)
    crop = random_resized_crop(image, 8, scale=(1.0, 1.0), ratio=(1.0, 1.0))
    assert torch.allclose(crop, torch.full((2, 3, 8, 8), 0.25), atol=1e-6)


def test_blur_keeps_mean_and_skips_unselected_samples() -> None:
    torch.manual_seed(0)
    images = torch.rand(4, 3, 24, 24)
    blurred = gaussian_blur(images, (1.0, 1.5), p=1.0)
    assert blurred.std() < images.std()
    assert torch.allclose(blurred.mean(), images.mean(), atol=0.02)
    assert torch.allclose(gaussian_blur(images, (1.0, 1.5), p=0.0), images, atol=1e-6)


def test_colour_jitter_leaves_grey_images_grey() -> None:
    torch.manual_seed(0)
    grey = torch.rand(5, 1, 8, 8).expand(5, 3, 8, 8)
    out = colour_jitter(grey, p=1.0)
    assert torch.allclose(out[:, 0], out[:, 1], atol=1e-4)
    assert torch.allclose(out[:, 1], out[:, 2], atol=1e-4)


def test_flips_move_cell_labels_with_the_image() -> None:
    torch.manual_seed(0)
    # Each cell of a 2 x 3 grid is filled with its own label value.
    labels = torch.arange(6).view(1, 2, 3).repeat(8, 1, 1)
    images = (
        labels.repeat_interleave(4, 1).repeat_interleave(4, 2)[:, None].float().repeat(1, 3, 1, 1)
    )
    flipped, new_labels = flip_grid(images, labels)
    pooled = torch.nn.functional.adaptive_avg_pool2d(flipped[:, 0], (2, 3))
    assert torch.equal(pooled.round().long(), new_labels)
    assert not torch.equal(new_labels, labels)  # some of the 8 were flipped
    strong, strong_labels = strong_whole_image(images / 5, labels)
    assert strong.shape[:2] == (8, 3) and strong_labels.shape == labels.shape


def test_trains_an_encoder_that_models_load(survey: SyntheticSurvey, tmp_path: Path) -> None:
    out = tmp_path / "encoder.pt"
    reports: list[Progress] = []
    payload = train_simclr(survey.root, out=out, epochs=2, seed=0, progress=reports.append, **FAST)
    history = payload["meta"]["provenance"]["history"]
    assert len(history) == 2 and all(torch.isfinite(torch.tensor(h["loss"])) for h in history)
    assert payload["meta"]["provenance"]["patches"] == 16
    model = create_model(4, encoder_weights=out)
    for key, value in payload["encoder"].items():
        assert torch.equal(model.encoder.state_dict()[key], value)
    assert reports[-1].fraction == 1.0
    assert not checkpoint_path_for(out).exists()


def test_seeded_runs_repeat(survey: SyntheticSurvey, tmp_path: Path) -> None:
    a = train_simclr(survey.root, out=tmp_path / "a.pt", epochs=1, seed=3, **FAST)
    b = train_simclr(survey.root, out=tmp_path / "b.pt", epochs=1, seed=3, **FAST)
    for key, value in a["encoder"].items():
        assert torch.equal(value, b["encoder"][key]), key


def test_interrupt_and_resume(survey: SyntheticSurvey, tmp_path: Path) -> None:
    out = tmp_path / "enc.pt"

    def cancel(progress: Progress) -> None:
        if progress.stage == "simclr" and progress.epoch == 1 and progress.step == 1:
            assert load_checkpoint(checkpoint_path_for(out))["epoch"] == 1
            raise TrainingCancelled("stop")

    with pytest.raises(TrainingCancelled):
        train_simclr(survey.root, out=out, epochs=2, seed=0, progress=cancel, **FAST)
    assert not out.exists()
    payload = train_simclr(survey.root, out=out, epochs=2, seed=0, resume=True, **FAST)
    assert payload["meta"]["provenance"]["epochs_run"] == 2
    model = create_model(2)
    load_encoder_weights(model, out)


def test_errors(survey: SyntheticSurvey, tmp_path: Path) -> None:
    with pytest.raises(SeagrassError, match="no images found"):
        (tmp_path / "empty").mkdir()
        train_simclr(tmp_path / "empty", out=tmp_path / "e.pt", epochs=1)
    with pytest.raises(SeagrassError, match="at least 2"):
        train_simclr(survey.root, out=tmp_path / "e.pt", epochs=1, batch_size=1)
    with pytest.raises(SeagrassError, match="crop_size must be at least 32"):
        train_simclr(survey.root, out=tmp_path / "e.pt", epochs=1, crop_size=16)


def test_cli(survey: SyntheticSurvey, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "enc.pt"
    code = cli_main(
        [
            "train",
            "simclr",
            "--data",
            str(survey.root),
            "--out",
            str(out),
            "--epochs",
            "1",
            "--batch-size",
            "8",
            "--patch-size",
            "32",
            "--rows",
            "2",
            "--cols",
            "2",
            "--threads",
            "1",
            "--colour-jitter",
            "0.8",
        ]
    )
    assert code == 0 and out.is_file()
    assert f"saved encoder {out}" in capsys.readouterr().out
    assert "'colour_jitter': 0.8" in str(torch.load(out, weights_only=False)["meta"])
    code = cli_main(["train", "simclr", "--data", str(tmp_path / "nope"), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1 and "data folder not found" in err and len(err.strip().splitlines()) == 1
    code = cli_main(
        ["train", "simclr", "--data", str(survey.root), "--out", str(out), "--batch-size", "0"]
    )
    assert code == 1 and "--batch-size must be positive" in capsys.readouterr().err
    code = cli_main(
        ["train", "simclr", "--data", str(survey.root), "--out", str(out), "--colour-jitter", "2"]
    )
    assert code == 1 and "colour_jitter must be between 0 and 1" in capsys.readouterr().err
