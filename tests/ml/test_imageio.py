import io
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ml.errors import ImageError
from ml.imageio import find_images, header_orientation, load_image


def _encode(image: Image.Image, fmt: str, **params: object) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format=fmt, **params)
    return buffer.getvalue()


def _jpeg(width: int = 64, height: int = 32) -> bytes:
    array = np.zeros((height, width, 3), dtype=np.uint8)
    array[:, : width // 2] = (255, 0, 0)
    array[:, width // 2 :] = (0, 0, 255)
    return _encode(Image.fromarray(array), "JPEG", quality=95)


def test_exif_orientation_is_applied(tmp_path: Path) -> None:
    image = Image.open(io.BytesIO(_jpeg(64, 32)))
    exif = Image.Exif()
    exif[0x0112] = 6  # stored sideways: display after a 90 degree clockwise turn
    path = tmp_path / "rotated.jpg"
    image.save(path, format="JPEG", exif=exif.tobytes(), quality=95)
    loaded = load_image(path)
    assert (loaded.width, loaded.height) == (32, 64)
    assert loaded.image.size == (32, 64)
    pixels = np.asarray(loaded.image).astype(int)
    # the left (red) half of the stored image becomes the top after the turn
    assert pixels[5, 16, 0] > 200 and pixels[5, 16, 2] < 60
    assert pixels[58, 16, 2] > 200 and pixels[58, 16, 0] < 60


def test_exif_orientation_with_reduced_decode(tmp_path: Path) -> None:
    image = Image.open(io.BytesIO(_jpeg(640, 320)))
    exif = Image.Exif()
    exif[0x0112] = 6
    path = tmp_path / "rotated.jpg"
    image.save(path, format="JPEG", exif=exif.tobytes())
    loaded = load_image(path, reduce_to=(80, 160))
    assert (loaded.width, loaded.height) == (320, 640)
    assert loaded.image.size == (80, 160)  # JPEG draft at 1/4, still upright


def test_reduced_decode_keeps_full_size_and_covers_request() -> None:
    loaded = load_image(_jpeg(800, 400), reduce_to=(150, 70))
    assert (loaded.width, loaded.height) == (800, 400)
    assert loaded.image.width >= 150 and loaded.image.height >= 70
    assert loaded.image.width < 800


def _mode_image(mode: str) -> tuple[Image.Image, str]:
    size = (20, 10)
    if mode == "I;16":
        array = np.full((10, 20), 65535, dtype=np.uint16)
        array[:, :10] = 0
        image = Image.fromarray(array)
        assert image.mode == "I;16"
        return image, "PNG"
    if mode == "CMYK":
        return Image.new("CMYK", size, (0, 255, 255, 0)), "JPEG"
    if mode == "P":
        return Image.new("RGB", size, (0, 200, 0)).convert("P"), "PNG"
    colour = {"L": 128, "LA": (128, 255), "RGBA": (10, 20, 30, 255)}[mode]
    return Image.new(mode, size, colour), "PNG"


@pytest.mark.parametrize("mode", ["L", "LA", "P", "RGBA", "CMYK", "I;16"])
def test_every_mode_becomes_rgb(mode: str) -> None:
    image, fmt = _mode_image(mode)
    loaded = load_image(_encode(image, fmt))
    assert loaded.image.mode == "RGB"
    assert loaded.image.size == (20, 10) == (loaded.width, loaded.height)
    pixels = np.asarray(loaded.image).astype(int)
    if mode == "I;16":
        assert pixels[0, 0].tolist() == [0, 0, 0]
        assert pixels[0, 15].tolist() == [255, 255, 255]
    if mode == "CMYK":  # cyan ink 0, magenta and yellow full: red
        assert pixels[5, 5, 0] > 200 and pixels[5, 5, 1] < 60
    if mode == "P":
        assert pixels[5, 5, 1] > 150


def test_transparency_is_flattened_onto_black() -> None:
    loaded = load_image(_encode(Image.new("RGBA", (4, 4), (255, 255, 255, 0)), "PNG"))
    assert np.asarray(loaded.image).max() == 0


def test_truncated_jpeg(tmp_path: Path) -> None:
    path = tmp_path / "cut.jpg"
    path.write_bytes(_jpeg(256, 256)[:400])
    with pytest.raises(ImageError, match=r"cut\.jpg: corrupt or truncated"):
        load_image(path)


def test_text_file_named_jpg(tmp_path: Path) -> None:
    path = tmp_path / "notes.jpg"
    path.write_text("these are my field notes\n")
    with pytest.raises(ImageError, match="not an image file"):
        load_image(path)


def test_empty_file_and_empty_bytes(tmp_path: Path) -> None:
    path = tmp_path / "empty.jpg"
    path.write_bytes(b"")
    with pytest.raises(ImageError, match=r"empty\.jpg: empty file \(0 bytes\)"):
        load_image(path)
    with pytest.raises(ImageError, match="empty file"):
        load_image(b"")


def _chunk(kind: bytes, data: bytes) -> bytes:
    body = kind + data
    return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)


def _png_header(width: int, height: int) -> bytes:
    """A tiny PNG whose header claims width x height pixels."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _chunk(b"IHDR", ihdr)
        + _chunk(b"IDAT", zlib.compress(b"\x00" * 64))
        + _chunk(b"IEND", b"")
    )


def test_png_orientation_from_exif_before_the_pixels() -> None:
    exif = Image.Exif()
    exif[0x0112] = 6
    data = _encode(Image.open(io.BytesIO(_jpeg(64, 32))), "PNG", exif=exif)
    assert data.index(b"eXIf") < data.index(b"IDAT")  # where Pillow writes it
    with Image.open(io.BytesIO(data)) as image:
        assert header_orientation(image) == 6
    loaded = load_image(data)
    assert (loaded.width, loaded.height) == loaded.image.size == (32, 64)
    assert np.asarray(loaded.image)[5, 16, 0] > 200  # the red left half is on top


def test_png_orientation_never_decodes_the_pixels() -> None:
    # 12000 x 12000 px declared, a few bytes of pixel data: reading the orientation
    # must not decode (Pillow would allocate 576 MB and then fail on the short data).
    with Image.open(io.BytesIO(_png_header(12_000, 12_000))) as image:
        assert header_orientation(image) == 1


def test_decompression_bomb_is_refused_before_decoding(tmp_path: Path) -> None:
    path = tmp_path / "bomb.png"
    path.write_bytes(_png_header(100_000, 100_000))
    with pytest.raises(ImageError, match="decompression bomb"):
        load_image(path)


def test_our_pixel_limit_applies() -> None:
    data = _encode(Image.new("RGB", (200, 200)), "PNG")
    with pytest.raises(ImageError, match="exceeds the limit of 1,000 pixels"):
        load_image(data, max_pixels=1000)


def test_missing_file_and_directory(tmp_path: Path) -> None:
    with pytest.raises(ImageError, match="file not found"):
        load_image(tmp_path / "nope.jpg")
    with pytest.raises(ImageError, match="is a directory"):
        load_image(tmp_path)


def test_find_images_sorted_recursive_without_hidden(tmp_path: Path) -> None:
    (tmp_path / "b").mkdir()
    (tmp_path / ".cache").mkdir()
    for name in ("b/2.JPG", "a.png", ".cache/x.jpg", "b/.hidden.jpg", "notes.txt"):
        (tmp_path / name).write_bytes(b"x")
    found = [path.relative_to(tmp_path).as_posix() for path in find_images(tmp_path)]
    assert found == ["a.png", "b/2.JPG"]
    assert find_images(tmp_path / "a.png") == [tmp_path / "a.png"]


def test_real_photo(sample_photo: Path) -> None:
    loaded = load_image(sample_photo)
    assert (loaded.width, loaded.height) == (904, 470)
    assert loaded.image.mode == "RGB"
