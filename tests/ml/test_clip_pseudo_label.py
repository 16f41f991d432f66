"""Zero-shot pseudo-labels: the grouping rule on hand-made similarities, then the whole
pipeline (library and CLI) on a tiny CLIP saved as a local checkpoint."""

from __future__ import annotations

import csv
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from ml.cli import main as cli_main
from ml.clip.loader import ClipModel, load_clip
from ml.clip.prompts import PromptSet, default_prompts, save_prompts
from ml.clip.pseudo_label import (
    decide_label,
    group_probabilities,
    labelling_fingerprint,
    pseudo_label,
    write_pseudo_labels,
)
from ml.datasets import scan_labelled_folder
from ml.errors import SeagrassError
from ml.labels import read_cell_label_rows
from ml.synthetic import SyntheticSurvey, make_survey
from ml.training.runtime import torch_threads
from tests.support.tiny_clip import TinyClip, build_tiny_clip

CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]
ROWS, COLS = 3, 4


@pytest.fixture(autouse=True)
def one_thread() -> Iterator[None]:
    # The suite shares 2 cores with other processes (2-core build machines).
    with torch_threads(1):
        yield


@pytest.fixture(scope="module")
def tiny_clip(tmp_path_factory: pytest.TempPathFactory) -> TinyClip:
    return build_tiny_clip(tmp_path_factory.mktemp("tiny-clip"))


@pytest.fixture(scope="module")
def clip(tiny_clip: TinyClip) -> ClipModel:
    return load_clip(str(tiny_clip.config), str(tiny_clip.checkpoint), device="cpu")


@pytest.fixture(scope="module")
def survey(tmp_path_factory: pytest.TempPathFactory) -> SyntheticSurvey:
    return make_survey(
        tmp_path_factory.mktemp("survey"), images=5, rows=ROWS, cols=COLS, cell_size=(40, 32)
    )


# ------------------------------------------------------------------ the rule itself


def test_group_probabilities_sum_prompts_and_follow_the_top_prompt() -> None:
    # Prompts: 0 -> group 0 (background), 1 and 2 -> group 1 (seagrass).
    probs = torch.tensor(
        [
            [0.40, 0.30, 0.30],  # top prompt is background though seagrass sums to 0.6
            [0.10, 0.80, 0.10],
            [0.20, 0.20, 0.60],
        ]
    )
    grouped, winners = group_probabilities(probs.log(), [0, 1, 1], 2)
    assert torch.allclose(grouped, torch.tensor([[0.4, 0.6], [0.1, 0.9], [0.2, 0.8]]), atol=1e-6)
    assert winners.tolist() == [0, 1, 1]
    assert torch.allclose(grouped.sum(dim=1), torch.ones(3))


def test_group_probabilities_with_cosine_similarities_and_logit_scale() -> None:
    # Unit text features along axes; an image feature close to prompt 2's axis.
    text = torch.eye(4)
    image = torch.nn.functional.normalize(torch.tensor([[0.1, 0.2, 0.9, 0.3]]), dim=1)
    grouped, winners = group_probabilities(100.0 * image @ text.T, [0, 0, 1, 2], 3)
    assert winners.tolist() == [1]
    assert grouped[0, 1] > 0.99
    with pytest.raises(ValueError):
        group_probabilities(torch.zeros(2, 3), [0, 1], 2)


def test_decide_label() -> None:
    prompts = default_prompts(["Background", "Seagrass", "Fish"])
    wetlands = ["Background", "Seagrass", "Fish"]
    assert decide_label("Background", "Seagrass", prompts, wetlands) == "Background"
    assert decide_label("Seagrass", "Seagrass", prompts, wetlands) == "Seagrass"
    assert decide_label("Fish", "Seagrass", prompts, wetlands) == "Fish"
    assert decide_label("Fish", "Background", prompts, wetlands) == "Fish"
    # Seagrass seen in an image tagged background or as the outlier class: no species.
    assert decide_label("Seagrass", "Background", prompts, wetlands) == "Background"
    assert decide_label("Seagrass", "Fish", prompts, wetlands) == "Background"
    # A project without Fish: the outlier group falls back to background.
    assert decide_label("Fish", "Ferny", prompts, CLASSES) == "Background"
    assert decide_label("Seagrass", "Strappy", prompts, CLASSES) == "Strappy"
    # No image labels (Global Wetlands): a seagrass group names its own class.
    assert decide_label("Seagrass", None, prompts, wetlands) == "Seagrass"
    assert decide_label("Fish", None, prompts, wetlands) == "Fish"
    assert decide_label("Background", None, prompts, wetlands) == "Background"
    with pytest.raises(SeagrassError, match="not a class"):
        decide_label("Seagrass", None, prompts, CLASSES)
    several = PromptSet(
        {"Background": ["sand"], "Grass": ["grass"], "Plants": ["plants"]}, {"Background"}
    )
    assert decide_label("Plants", "Rounded", several, CLASSES) == "Rounded"


# ------------------------------------------------------------------ the pipeline


def test_every_cell_is_labelled_once_with_consistent_groups(
    clip: ClipModel, survey: SyntheticSurvey
) -> None:
    prompts = default_prompts(CLASSES)
    labels = pseudo_label(survey.root, clip=clip, prompts=prompts, rows=ROWS, cols=COLS)
    cells = [(c.image, c.row, c.col) for c in labels]
    expected = {(k, r, c) for k in survey.image_keys for r in range(ROWS) for c in range(COLS)}
    assert len(cells) == len(set(cells)) == len(expected)
    assert set(cells) == expected
    for cell in labels:
        folder = cell.image.split("/")[0]
        assert set(cell.probs) == {"Background", "Seagrass"}
        assert sum(cell.probs.values()) == pytest.approx(1.0, abs=1e-4)
        assert cell.group in cell.probs
        if folder == "Background" or cell.group == "Background":
            assert cell.label == "Background"
        else:
            assert cell.label == folder


def test_batching_does_not_change_labels(clip: ClipModel, survey: SyntheticSurvey) -> None:
    records = scan_labelled_folder(survey.root)[1][:2]
    small = pseudo_label(
        records,
        clip=clip,
        root=survey.root,
        rows=ROWS,
        cols=COLS,
        batch_size=5,
        classes=CLASSES,
        mixed_precision=False,
    )
    large = pseudo_label(
        records,
        clip=clip,
        root=survey.root,
        rows=ROWS,
        cols=COLS,
        batch_size=64,
        classes=CLASSES,
        mixed_precision=False,
    )
    assert [(c.image, c.row, c.col, c.label) for c in small] == [
        (c.image, c.row, c.col, c.label) for c in large
    ]
    for a, b in zip(small, large, strict=True):
        assert a.probs == pytest.approx(b.probs, abs=1e-4)


def test_csv_columns_and_round_trip(
    clip: ClipModel, survey: SyntheticSurvey, tmp_path: Path
) -> None:
    prompts = default_prompts(["Background", "Ferny", "Rounded", "Strappy", "Fish"])
    labels = pseudo_label(
        survey.root, clip=clip, prompts=prompts, rows=ROWS, cols=COLS, classes=CLASSES
    )
    out = write_pseudo_labels(tmp_path / "cells.csv", labels, prompts)
    with out.open(encoding="utf-8", newline="") as handle:
        header = next(csv.reader(handle))
    assert header == [
        "image",
        "row",
        "col",
        "label",
        "prob_Background",
        "prob_Seagrass",
        "prob_Fish",
    ]
    rows = read_cell_label_rows(out, CLASSES)  # Fish maps to Background here
    assert len(rows) == len(labels)
    for row, cell in zip(rows, labels, strict=True):
        assert (row.image, row.row, row.col, row.label) == (
            cell.image,
            cell.row,
            cell.col,
            cell.label,
        )
        total = sum(float(row.extra[f"prob_{g}"]) for g in ("Background", "Seagrass", "Fish"))
        assert total == pytest.approx(1.0, abs=1e-4)


def test_progress_reports_every_image(clip: ClipModel, survey: SyntheticSurvey) -> None:
    seen: list[float] = []
    pseudo_label(
        survey.root, clip=clip, rows=ROWS, cols=COLS, progress=lambda p: seen.append(p.fraction)
    )
    assert seen[-1] == 1.0
    assert len(seen) == len(survey.image_keys) + 1
    assert seen == sorted(seen)


def test_fingerprint_depends_on_prompts_weights_and_grid(clip: ClipModel) -> None:
    base = default_prompts()
    fish = default_prompts(["Background", "Seagrass", "Fish"])
    one = labelling_fingerprint(base, clip, 5, 8)
    assert one == labelling_fingerprint(default_prompts(), clip, 5, 8)
    assert one != labelling_fingerprint(fish, clip, 5, 8)
    assert one != labelling_fingerprint(base, clip, 4, 6)


def test_bad_library_input(clip: ClipModel, survey: SyntheticSurvey, tmp_path: Path) -> None:
    with pytest.raises(SeagrassError, match="not found"):
        pseudo_label(tmp_path / "missing", clip=clip)
    with pytest.raises(SeagrassError, match="batch size"):
        pseudo_label(survey.root, clip=clip, batch_size=0)
    with pytest.raises(SeagrassError, match="grid"):
        pseudo_label(survey.root, clip=clip, rows=0)
    with pytest.raises(SeagrassError, match="no images"):
        pseudo_label([], clip=clip)
    with pytest.raises(SeagrassError, match="not classes"):
        records = scan_labelled_folder(survey.root)[1]
        pseudo_label(records, clip=clip, classes=["Background", "Ferny"])
    broken = tmp_path / "data" / "Ferny"
    broken.mkdir(parents=True)
    (broken / "bad.png").write_bytes(b"not an image")
    with pytest.raises(SeagrassError, match=r"bad\.png"):
        pseudo_label(tmp_path / "data", clip=clip, classes=["Background", "Ferny"])


def test_without_image_labels_cells_take_their_group_class(
    clip: ClipModel, survey: SyntheticSurvey, tmp_path: Path
) -> None:
    # A flat folder, no tags: CLIP is the only supervision (the Global Wetlands case).
    flat = tmp_path / "flat"
    flat.mkdir()
    for key in survey.image_keys[:2]:
        (flat / key.replace("/", "_")).write_bytes((survey.root / key).read_bytes())
    wetlands = ["Background", "Seagrass", "Fish"]
    prompts = default_prompts(wetlands)
    labels = pseudo_label(
        flat,
        clip=clip,
        prompts=prompts,
        rows=ROWS,
        cols=COLS,
        classes=wetlands,
        image_labels=False,
    )
    assert len(labels) == 2 * ROWS * COLS
    for cell in labels:
        assert cell.label == cell.group  # every group here is named like its class
        assert "/" not in cell.image
    with pytest.raises(SeagrassError, match="needs the class list"):
        pseudo_label(flat, clip=clip, image_labels=False)
    with pytest.raises(SeagrassError, match="not a class"):
        pseudo_label(flat, clip=clip, classes=CLASSES, image_labels=False)


# ------------------------------------------------------------------ the CLI


def test_cli_with_local_checkpoint_and_prompt_file(
    tiny_clip: TinyClip,
    survey: SyntheticSurvey,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    prompts = tmp_path / "prompts.yaml"
    save_prompts(
        PromptSet(
            {"Sand": ["a photo of sand"], "Grass": ["a photo of seagrass"], "Fish": ["a fish"]},
            {"Sand"},
            {"Fish": "Fish"},
        ),
        prompts,
    )
    out = tmp_path / "pl.csv"
    code = cli_main(
        [
            "pseudo-label",
            "--data",
            str(survey.root),
            "--out",
            str(out),
            "--clip-model",
            str(tiny_clip.config),
            "--clip-pretrained",
            str(tiny_clip.checkpoint),
            "--prompts",
            str(prompts),
            "--rows",
            str(ROWS),
            "--cols",
            str(COLS),
            "--batch-size",
            "7",
            "--device",
            "cpu",
        ]
    )
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert f"wrote {len(survey.image_keys) * ROWS * COLS} cells" in captured.out
    with out.open(encoding="utf-8", newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == ["image", "row", "col", "label", "prob_Sand", "prob_Grass", "prob_Fish"]
    assert len(rows) == len(survey.image_keys) * ROWS * COLS
    assert {row["label"] for row in rows} <= set(CLASSES)


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        (["--batch-size", "0"], "--batch-size"),
        (["--prompts", "/nonexistent/prompts.yaml"], "prompts file not found"),
        (["--rows", "0"], "grid"),
        (["--device", "cuda:7"], "cuda"),
        (["--no-image-labels"], "needs --classes"),
        (
            ["--prompts", "global-wetlands", "--no-image-labels", "--classes", "Background,Kelp"],
            "not a class",
        ),
    ],
)
def test_cli_bad_arguments_give_one_line(
    extra: list[str],
    expected: str,
    tiny_clip: TinyClip,
    survey: SyntheticSurvey,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    if extra[0] == "--device" and torch.cuda.is_available():
        pytest.skip("a CUDA device exists here")
    code = cli_main(
        [
            "pseudo-label",
            "--data",
            str(survey.root),
            "--out",
            str(tmp_path / "x.csv"),
            "--clip-model",
            str(tiny_clip.config),
            "--clip-pretrained",
            str(tiny_clip.checkpoint),
            *extra,
        ]
    )
    err = capsys.readouterr().err.strip()
    assert code == 1
    assert len(err.splitlines()) == 1 and expected in err
    assert not (tmp_path / "x.csv").exists()


def test_cli_missing_data_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = cli_main(["pseudo-label", "--data", str(tmp_path / "nope"), "--out", "x.csv"])
    err = capsys.readouterr().err.strip()
    assert code == 1 and "data folder not found" in err and len(err.splitlines()) == 1
