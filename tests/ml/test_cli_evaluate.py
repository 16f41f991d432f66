"""``seagrass evaluate`` end to end on a tiny synthetic survey with untrained bundles."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from ml.bundle import new_bundle, save_bundle
from ml.classes import DEFAULT_CLASSES
from ml.cli import main
from ml.datasets import scan_labelled_folder
from ml.labels import read_cell_labels
from ml.metrics import classification_report
from ml.predictor import Predictor, PredictResult
from ml.synthetic import make_patch_set, make_survey

CLASSES = list(DEFAULT_CLASSES)
ROWS, COLS = 2, 3


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("evaluate")
    survey = make_survey(
        base / "survey", images=5, seed=7, rows=ROWS, cols=COLS, cell_size=(32, 32)
    )
    patches = make_patch_set(base / "patches", patches_per_class=2, seed=7, size=32)
    torch.manual_seed(0)
    paths = {"root": survey.root, "cells": survey.cells_csv, "patches": patches.root}
    for kind in ("seafeats", "seaclip"):
        paths[kind] = base / f"{kind}.pt"
        save_bundle(new_bundle(kind, CLASSES, rows=ROWS, cols=COLS, patch_size=32), paths[kind])
    other = new_bundle("seaclip", ["Background", "Seagrass"], rows=ROWS, cols=COLS, patch_size=32)
    paths["binary"] = base / "binary.pt"
    save_bundle(other, paths["binary"])
    return paths


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> Iterator[None]:
    # Batches of one 32 px patch gain nothing from threads, and on a shared machine two
    # intra-op threads can be ten times slower than one.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def spy(monkeypatch: pytest.MonkeyPatch) -> dict[Path, np.ndarray]:
    """Records the grid labels of every prediction the CLI makes, by image path."""
    seen: dict[Path, np.ndarray] = {}
    original = Predictor.predict_many

    def recording(self: Predictor, sources: Any, **kwargs: Any) -> Iterator[PredictResult]:
        for result in original(self, sources, **kwargs):
            seen[Path(str(result.source))] = result.prediction.grid_labels()
            yield result

    monkeypatch.setattr(Predictor, "predict_many", recording)
    return seen


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = main(["evaluate", *argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _models(data: dict[str, Path]) -> list[str]:
    return ["--model", str(data["seafeats"]), "--model", str(data["seaclip"])]


def test_patch_set_report_equals_metrics_on_same_predictions(
    data: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    spy: dict[Path, np.ndarray],
) -> None:
    out = tmp_path / "report.json"
    argv = [*_models(data), "--patches", str(data["patches"]), "--precision", "fp32"]
    code, stdout, _ = _run([*argv, "--out", str(out)], capsys)
    assert code == 0
    report = json.loads(out.read_text())
    classes, records = scan_labelled_folder(data["patches"], CLASSES)
    assert set(spy) == {r.path for r in records}
    assert all(grid.shape == (1, 1) for grid in spy.values())
    y_true = [classes.index(r.label or "") for r in records]
    y_pred = [int(spy[r.path][0, 0]) for r in records]
    expected = classification_report(y_true, y_pred, CLASSES).to_dict()
    assert report["report"] == json.loads(json.dumps(expected))
    assert report["mode"] == "patches" and report["scored_patches"] == 8
    assert [m["kind"] for m in report["models"]] == ["seafeats", "seaclip"]
    assert all(len(m["sha256"]) == 64 for m in report["models"])
    assert "Strappy" in stdout and "overall" in stdout and f"wrote {out}" in stdout


def test_images_report_equals_metrics_on_same_predictions(
    data: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    spy: dict[Path, np.ndarray],
) -> None:
    out = tmp_path / "images.json"
    argv = [
        "--model",
        str(data["seafeats"]),
        "--images",
        str(data["root"]),
        "--labels",
        str(data["cells"]),
    ]
    code, stdout, _ = _run([*argv, "--precision", "fp32", "--out", str(out)], capsys)
    assert code == 0, stdout
    report = json.loads(out.read_text())
    labels = read_cell_labels(data["cells"], CLASSES)
    assert set(spy) == {data["root"] / key for key in labels}
    y_true: list[int] = []
    y_pred: list[int] = []
    for key, cells in labels.items():
        grid = spy[data["root"] / key]
        assert grid.shape == (ROWS, COLS)
        for (row, col), label in cells.items():
            y_true.append(label)
            y_pred.append(int(grid[row, col]))
    expected = classification_report(y_true, y_pred, CLASSES).to_dict()
    assert report["report"] == json.loads(json.dumps(expected))
    assert report["grid"] == [ROWS, COLS] and report["images"] == 5
    assert report["scored_patches"] == 5 * ROWS * COLS
    assert set(report["cover_error"]) == set(CLASSES)
    assert "cells from 5 image(s)" in stdout


def test_naive_baseline(
    data: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "naive.json"
    argv = ["--naive", "--images", str(data["root"]), "--labels", str(data["cells"])]
    code, _, _ = _run([*argv, "--out", str(out)], capsys)
    assert code == 0
    report = json.loads(out.read_text())
    labels = read_cell_labels(data["cells"], CLASSES)
    y_true, y_pred = [], []
    for key, cells in labels.items():
        folder = CLASSES.index(key.split("/")[0])
        y_true += list(cells.values())
        y_pred += [folder] * len(cells)
    expected = classification_report(y_true, y_pred, CLASSES).to_dict()
    assert report["report"] == json.loads(json.dumps(expected))
    per_class = report["report"]["per_class"]
    # Only background images are called background, and all their cells are background;
    # seagrass images' background cells are what the naive baseline gets wrong.
    assert per_class["Background"]["precision"] == 1.0
    assert per_class["Background"]["recall"] < 1.0
    assert all(per_class[name]["recall"] == 1.0 for name in CLASSES[1:])
    assert report["mode"] == "naive" and report["models"] == []
    # Naive cover error per image is the share of background cells in seagrass images.
    assert report["cover_error"]["Background"] > 0


def test_corrupt_patch_is_skipped_and_reported(
    data: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = tmp_path / "patches"
    (root / "Ferny").mkdir(parents=True)
    (root / "Ferny" / "good.png").write_bytes(
        next((data["patches"] / "Ferny").iterdir()).read_bytes()
    )
    (root / "Ferny" / "bad.png").write_text("not a png")
    out = tmp_path / "r.json"
    code, _, stderr = _run(
        ["--model", str(data["seaclip"]), "--patches", str(root), "--out", str(out)], capsys
    )
    assert code == 1
    assert "skipped:" in stderr and "bad.png" in stderr and "Traceback" not in stderr
    report = json.loads(out.read_text())
    assert report["scored_patches"] == 1 and len(report["skipped"]) == 1


def _cells_csv(tmp_path: Path, rows: str) -> Path:
    tmp_path.mkdir(parents=True, exist_ok=True)
    path = tmp_path / "cells.csv"
    path.write_text("image,row,col,label\n" + rows)
    return path


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--patches", "{patches}", "--model", "{binary}"], "not classes"),
        (["--patches", "{patches}", "--model", "{seaclip}", "--model", "{binary}"], "class list"),
        (["--patches", "{tmp}/empty", "--model", "{seaclip}"], "no images"),
        (["--patches", "{tmp}/nope", "--model", "{seaclip}"], "not found"),
        (["--patches", "{patches}", "--model", "{tmp}/missing.pt"], "model file not found"),
        (["--patches", "{patches}", "--model", "{tmp}/garbage.pt"], "not a readable model"),
        (["--patches", "{patches}"], "at least one --model"),
        (["--patches", "{patches}", "--naive"], "go with --images"),
        (["--patches", "{patches}", "--model", "{seaclip}", "--rows", "2"], "do not apply"),
        (["--images", "{root}", "--model", "{seaclip}"], "needs --labels"),
        (["--images", "{root}", "--labels", "{cells}", "--naive", "--model", "{seaclip}"], "drop"),
        (["--images", "{root}", "--labels", "{unknown}", "--model", "{seaclip}"], "unknown label"),
        (["--images", "{root}", "--labels", "{unknown}", "--naive"], "unknown label"),
        (
            [
                "--images",
                "{root}",
                "--labels",
                "{cells}",
                "--naive",
                "--classes",
                "Background,Ferny",
            ],
            "not classes",
        ),
        (["--images", "{root}", "--labels", "{absent}", "--model", "{seaclip}"], "not found under"),
        (["--images", "{root}", "--labels", "{absent}", "--naive"], "not found under"),
        (["--images", "{root}", "--labels", "{outside}", "--model", "{seaclip}"], "outside the"),
        (
            ["--images", "{root}", "--labels", "{cells}", "--model", "{seaclip}", "--rows", "0"],
            "at least 1 row",
        ),
        (["--images", "{root}", "--labels", "{tmp}/no.csv", "--naive"], "labels file not found"),
        (["--images", "{tmp}/nope", "--labels", "{cells}", "--naive"], "not found"),
        (["--images", "{root}", "--labels", "{header}", "--naive"], "labels no cells"),
        (
            ["--images", "{root}", "--labels", "{cells}", "--naive", "--out", "{tmp}"],
            "cannot write",
        ),
        (["--images", "{tmp}/nope", "--labels", "{cells}", "--model", "{seaclip}"], "not found"),
        (["--images", "{tmp}/empty", "--labels", "{cells}", "--model", "{seaclip}"], "no images"),
    ],
)
def test_hostile_input_gives_one_line_error(
    data: dict[str, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    argv: list[str],
    message: str,
) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "garbage.pt").write_bytes(b"\x00garbage")
    key = "Ferny/img_0001.png"
    names = {
        **{k: str(v) for k, v in data.items()},
        "tmp": str(tmp_path),
        "unknown": str(_cells_csv(tmp_path / "u", f"{key},0,0,Seaweed\n")),
        "absent": str(_cells_csv(tmp_path / "a", f"{key},0,0,Ferny\nFerny/gone.png,0,0,Ferny\n")),
        "outside": str(_cells_csv(tmp_path / "o", f"{key},0,{COLS},Ferny\n")),
        "header": str(_cells_csv(tmp_path / "h", "")),
    }
    code, _, stderr = _run([arg.format(**names) for arg in argv], capsys)
    assert code == 1
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], stderr
    assert "Traceback" not in stderr


def test_requires_a_data_source(data: dict[str, Path]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["evaluate", "--model", str(data["seaclip"])])
    assert info.value.code == 2


def test_real_photo_by_file_name(
    data: dict[str, Path],
    sample_photo: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    spy: dict[Path, np.ndarray],
) -> None:
    """A real JPEG, matched by bare file name, with only some cells labelled."""
    photo = tmp_path / "data" / "Strappy" / sample_photo.name
    photo.parent.mkdir(parents=True)
    photo.write_bytes(sample_photo.read_bytes())
    cells = _cells_csv(
        tmp_path, f"{sample_photo.name},0,0,Background\n{sample_photo.name},1,2,Strappy\n"
    )
    out = tmp_path / "r.json"
    root = str(tmp_path / "data")
    argv = ["--model", str(data["seaclip"]), "--images", root, "--labels", str(cells)]
    code, _, _ = _run([*argv, "--out", str(out)], capsys)
    assert code == 0
    report = json.loads(out.read_text())
    grid = spy[photo]
    assert grid.shape == (ROWS, COLS)
    expected = classification_report([0, 3], [grid[0, 0], grid[1, 2]], CLASSES).to_dict()
    assert report["report"] == json.loads(json.dumps(expected))
    assert report["scored_patches"] == 2
    code, _, _ = _run(
        ["--naive", "--images", root, "--labels", str(cells), "--out", str(out)], capsys
    )
    assert code == 0
    naive = json.loads(out.read_text())
    assert naive["report"]["accuracy"] == 0.5
    # No Background folder, but class 0 is background all the same.
    assert naive["report"]["classes"] == ["Background", "Strappy"]
