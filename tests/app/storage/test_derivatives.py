"""Thumbnails and display images: right size, EXIF orientation, generated once."""

from __future__ import annotations

import io
import threading
from pathlib import Path

import pytest
from PIL import Image

from app.storage import LocalStorage, ObjectNotFound, derivatives
from app.storage.derivatives import derivative_key, get_derivative
from ml.errors import ImageError


@pytest.fixture
def storage(tmp_path: Path) -> LocalStorage:
    return LocalStorage(tmp_path / "files")


def _jpeg(size: tuple[int, int], orientation: int | None = None) -> bytes:
    image = Image.new("RGB", size, (10, 120, 60))
    # A red block in the top-left corner of the stored pixels shows where rotation went.
    image.paste((255, 0, 0), (0, 0, size[0] // 4, size[1] // 4))
    out = io.BytesIO()
    exif = Image.Exif()
    if orientation is not None:
        exif[0x0112] = orientation
    image.save(out, format="JPEG", exif=exif.tobytes())
    return out.getvalue()


def test_thumb_and_display_sizes_of_the_sample_photo(
    storage: LocalStorage, sample_photo: Path
) -> None:
    source = storage.put_bytes(sample_photo.read_bytes()).key
    thumb = Image.open(storage.open(get_derivative(storage, source, "thumb")))
    assert thumb.format == "JPEG"
    assert thumb.size == (256, 133)  # 904x470 scaled to a 256 px long side
    display = Image.open(storage.open(get_derivative(storage, source, "display")))
    assert display.size == (904, 470)  # never upscaled


def test_large_jpeg_is_reduced_to_the_long_side(storage: LocalStorage) -> None:
    source = storage.put_bytes(_jpeg((3200, 1800))).key
    display = Image.open(storage.open(get_derivative(storage, source, "display")))
    assert display.size == (1600, 900)


def test_exif_orientation_is_applied(storage: LocalStorage) -> None:
    # Orientation 6: stored landscape, shown portrait (rotated 90 degrees clockwise).
    source = storage.put_bytes(_jpeg((400, 200), orientation=6)).key
    thumb = Image.open(storage.open(get_derivative(storage, source, "thumb"))).convert("RGB")
    assert thumb.size == (128, 256)
    # The red top-left block of the stored pixels is now at the top right.
    assert thumb.getpixel((120, 5))[0] > 200
    assert thumb.getpixel((5, 5))[0] < 100


def test_derivative_is_generated_once_and_cached(
    storage: LocalStorage, sample_photo: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    source = storage.put_bytes(sample_photo.read_bytes()).key
    calls: list[str] = []
    original = derivatives.render_derivative

    def counting(storage_: LocalStorage, key: str, kind: derivatives.DerivativeKind) -> bytes:
        calls.append(kind)
        return original(storage_, key, kind)

    monkeypatch.setattr(derivatives, "render_derivative", counting)
    results: list[str] = []
    threads = [
        threading.Thread(target=lambda: results.append(get_derivative(storage, source, "thumb")))
        for _ in range(6)
    ]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert get_derivative(storage, source, "thumb") == results[0]
    assert len(set(results)) == 1 and len(results) == 6
    assert calls == ["thumb"]
    assert results[0] == derivative_key(source, "thumb")
    assert derivative_key(source, "thumb") != derivative_key(source, "display")


def test_missing_or_undecodable_source(storage: LocalStorage) -> None:
    with pytest.raises(ObjectNotFound):
        get_derivative(storage, "1" * 64, "thumb")
    junk = storage.put_bytes(b"this is not an image").key
    with pytest.raises(ImageError, match="not a decodable image"):
        get_derivative(storage, junk, "thumb")
    assert not storage.exists(derivative_key(junk, "thumb"))


def test_bad_kind_and_key() -> None:
    with pytest.raises(ValueError, match="unknown derivative kind"):
        derivative_key("a" * 64, "huge")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        derivative_key("../etc/passwd", "thumb")
