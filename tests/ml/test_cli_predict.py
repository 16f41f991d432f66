import io
import json
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from ml.bundle import load_bundle
from ml.cli import main

CLASSES = "Background,Ferny,Rounded,Strappy"


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    folder = tmp_path_factory.mktemp("models")
    feats, clip = folder / "feats.pt", folder / "clip.pt"
    for kind, path, seed in (("seafeats", feats, "1"), ("seaclip", clip, "2")):
        args = ["init-model", "--kind", kind, "--classes", CLASSES, "--out", str(path)]
        assert main([*args, "--patch-size", "32", "--seed", seed]) == 0
    return feats, clip


def test_init_model_writes_an_untrained_bundle(models: tuple[Path, Path]) -> None:
    bundle = load_bundle(models[0])
    assert bundle.meta.kind == "seafeats" and bundle.meta.inference_path == "whole"
    assert bundle.meta.classes == CLASSES.split(",")
    assert (bundle.meta.rows, bundle.meta.cols, bundle.meta.patch_size) == (5, 8, 32)
    assert bundle.meta.provenance["trained"] is False
    assert bundle.meta.provenance["init"] == "random"
    other = load_bundle(models[1])
    assert other.meta.inference_path == "patch"
    assert not torch.equal(bundle.model.head[0].weight, other.model.head[0].weight)


def test_predict_end_to_end_on_the_real_photo(
    models: tuple[Path, Path],
    sample_photo: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out, overlays = tmp_path / "preds.jsonl", tmp_path / "overlays"
    args = ["predict", "--model", str(models[0]), "--model", str(models[1]), "--out", str(out)]
    assert main([*args, "--overlay-dir", str(overlays), str(sample_photo)]) == 0
    lines = out.read_text().splitlines()
    assert len(lines) == 1
    record = json.loads(lines[0])
    assert record["image"] == str(sample_photo)
    assert (record["width"], record["height"], record["rows"], record["cols"]) == (904, 470, 5, 8)
    assert record["classes"] == CLASSES.split(",")
    patches = record["patches"]
    assert len(patches) == 40
    assert [(p["row"], p["col"]) for p in patches] == [(r, c) for r in range(5) for c in range(8)]
    assert sum(p["w"] * p["h"] for p in patches) == 904 * 470
    for patch in patches:
        assert abs(sum(patch["probs"]) - 1.0) < 1e-4
        assert patch["label"] == record["classes"][int(np.argmax(patch["probs"]))]
    overlay = Image.open(overlays / "luderick-example.png")
    assert overlay.format == "PNG" and overlay.width >= 640
    assert "wrote 1 prediction" in capsys.readouterr().err
    assert not list(tmp_path.glob(".*tmp"))


def _png_bomb() -> bytes:
    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    ihdr = struct.pack(">IIBBBBB", 100_000, 100_000, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\x00" * 64))
        + chunk(b"IEND", b"")
    )


def _bad_inputs(folder: Path, sample_photo: Path) -> dict[str, tuple[Path, str]]:
    truncated = folder / "truncated.jpg"
    truncated.write_bytes(sample_photo.read_bytes()[:5000])
    text = folder / "notes.jpg"
    text.write_text("field notes, not a photo\n")
    empty = folder / "empty.jpg"
    empty.write_bytes(b"")
    bomb = folder / "bomb.png"
    bomb.write_bytes(_png_bomb())
    tiny = folder / "tiny.png"
    buffer = io.BytesIO()
    Image.new("RGB", (3, 3)).save(buffer, format="PNG")
    tiny.write_bytes(buffer.getvalue())
    no_images = folder / "no-images"
    no_images.mkdir()
    (no_images / "readme.txt").write_text("nothing here")
    return {
        "truncated": (truncated, "corrupt or truncated"),
        "text": (text, "not an image file"),
        "empty": (empty, "empty file"),
        "bomb": (bomb, "decompression bomb"),
        "tiny": (tiny, "smaller than the 5 x 8 grid"),
        "no-images": (no_images, "no images found"),
        "missing": (folder / "missing.jpg", "file not found"),
    }


@pytest.mark.parametrize(
    "case", ["truncated", "text", "empty", "bomb", "tiny", "no-images", "missing"]
)
def test_each_bad_input_is_one_line_and_exit_1(
    case: str,
    models: tuple[Path, Path],
    sample_photo: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    path, message = _bad_inputs(tmp_path, sample_photo)[case]
    out = tmp_path / "preds.jsonl"
    assert main(["predict", "--model", str(models[0]), "--out", str(out), str(path)]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1 and message in errors[0] and str(path) in errors[0]
    assert not out.exists()  # nothing good to write: no (partial) output file


def test_good_images_are_written_when_others_fail(
    models: tuple[Path, Path],
    sample_photo: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    bad = _bad_inputs(tmp_path, sample_photo)
    folder = tmp_path / "survey"
    folder.mkdir()
    (folder / "a.jpg").write_bytes(sample_photo.read_bytes())
    (folder / "b.jpg").write_bytes(b"")
    out = tmp_path / "preds.jsonl"
    inputs = [str(bad["truncated"][0]), str(folder), str(bad["text"][0]), str(sample_photo)]
    assert main(["predict", "--model", str(models[1]), "--out", str(out), *inputs]) == 1
    records = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["image"] for r in records] == [str(folder / "a.jpg"), str(sample_photo)]
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert len([line for line in err.splitlines() if "error:" in line]) == 3
    assert "wrote 2 prediction(s)" in err and "3 input(s) failed" in err


@pytest.mark.parametrize(
    ("extra", "message"),
    [(["--rows", "0"], "at least 1"), (["--cols", "-2"], "at least 1")],
)
def test_bad_grid_is_one_line(
    extra: list[str],
    message: str,
    models: tuple[Path, Path],
    sample_photo: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = tmp_path / "p.jsonl"
    args = ["predict", "--model", str(models[0]), "--out", str(out), *extra, str(sample_photo)]
    assert main(args) == 1
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1 and message in err


def test_missing_corrupt_and_mismatched_models_are_one_line(
    models: tuple[Path, Path],
    sample_photo: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(models[0].read_bytes()[:1000])
    other = tmp_path / "other.pt"
    assert (
        main(["init-model", "--kind", "seaclip", "--classes", "Bg,Seagrass", "--out", str(other)])
        == 0
    )
    capsys.readouterr()
    cases = [
        ([str(tmp_path / "nope.pt")], "model file not found"),
        ([str(corrupt)], "not a readable model bundle"),
        ([str(models[0]), str(other)], "share one class list"),
    ]
    for paths, message in cases:
        args = ["predict", "--out", str(tmp_path / "p.jsonl"), str(sample_photo)]
        for path in paths:
            args += ["--model", path]
        assert main(args) == 1
        err = capsys.readouterr().err.strip()
        assert "Traceback" not in err and len(err.splitlines()) == 1 and message in err


def test_bad_arguments_are_usage_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for args in (
        ["init-model", "--kind", "seafeats", "--classes", "Background", "--out", "m.pt"],
        ["init-model", "--kind", "resnet", "--classes", CLASSES, "--out", "m.pt"],
        [
            "init-model",
            "--kind",
            "seafeats",
            "--classes",
            CLASSES,
            "--out",
            "m.pt",
            "--patch-size",
            "8",
        ],
        ["predict", "--out", "p.jsonl", "x.jpg"],
    ):
        with pytest.raises(SystemExit) as exit_info:
            main(args)
        assert exit_info.value.code == 2
    assert "Traceback" not in capsys.readouterr().err
    assert (
        main(
            [
                "init-model",
                "--kind",
                "seafeats",
                "--classes",
                CLASSES,
                "--rows",
                "0",
                "--out",
                str(tmp_path / "m.pt"),
            ]
        )
        == 1
    )


def test_many_images_show_progress_on_stderr(
    models: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "survey"
    folder.mkdir()
    for index in range(6):
        Image.new("RGB", (80, 50), (index * 40, 100, 80)).save(folder / f"{index}.png")
    out = tmp_path / "preds.jsonl"
    assert main(["predict", "--model", str(models[0]), "--out", str(out), str(folder)]) == 0
    assert len(out.read_text().splitlines()) == 6
    err = capsys.readouterr().err
    assert "6/6" in err and "wrote 6 prediction(s)" in err


def test_the_seagrass_console_script_mounts_both_commands(
    sample_photo: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from app.cli import main as seagrass

    model, out = tmp_path / "m.pt", tmp_path / "p.jsonl"
    init = ["init-model", "--kind", "seaclip", "--classes", CLASSES, "--out", str(model)]
    assert seagrass([*init, "--patch-size", "32"]) == 0
    assert seagrass(["predict", "--model", str(model), "--out", str(out), str(sample_photo)]) == 0
    assert len(json.loads(out.read_text())["patches"]) == 40
    assert seagrass(["predict", "--model", str(model), "--out", str(out), str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "no images found" in err and "Traceback" not in err
