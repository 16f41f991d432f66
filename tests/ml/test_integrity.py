"""The upload integrity check: structural rules where they decide, a decode otherwise,
and never weaker than a decode."""

import io
import random
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ml.errors import ImageError
from ml.imageio import load_image
from ml.integrity import check_structure, inspect_image


def _photo(width: int = 640, height: int = 360, seed: int = 0) -> Image.Image:
    rng = np.random.default_rng(seed)
    coarse = Image.fromarray(rng.integers(0, 256, (9, 16, 3), dtype=np.uint8))
    base = np.asarray(coarse.resize((width, height), Image.Resampling.BICUBIC), dtype=np.int16)
    noisy = np.clip(base + rng.normal(0, 6, (height, width, 1)), 0, 255).astype(np.uint8)
    return Image.fromarray(noisy)


def _encode(image: Image.Image, fmt: str, **params: object) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format=fmt, **params)
    return buffer.getvalue()


@pytest.fixture(scope="module")
def jpeg() -> bytes:
    return _encode(_photo(), "JPEG", quality=90)


def _decodes(data: bytes) -> bool:
    try:
        load_image(data, reduce_to=(256, 256))
    except ImageError:
        return False
    return True


def test_whole_baseline_jpeg_is_checked_without_decoding(jpeg: bytes) -> None:
    info = inspect_image(jpeg)
    assert (info.width, info.height, info.format, info.mime) == (640, 360, "JPEG", "image/jpeg")
    assert info.checked == "structure"


def test_exif_orientation_swaps_the_reported_size(jpeg: bytes) -> None:
    exif = Image.Exif()
    exif[0x0112] = 6
    rotated = _encode(Image.open(io.BytesIO(jpeg)), "JPEG", exif=exif.tobytes(), quality=90)
    info = inspect_image(rotated)
    assert (info.width, info.height, info.checked) == (360, 640, "structure")


@pytest.mark.parametrize("keep", [0.1, 0.5, 0.99])
def test_truncated_jpeg_is_refused(jpeg: bytes, keep: float) -> None:
    with pytest.raises(ImageError, match="corrupt or truncated image \\(truncated"):
        inspect_image(jpeg[: int(len(jpeg) * keep)])


def test_jpeg_cut_inside_its_header_is_refused(jpeg: bytes) -> None:
    with pytest.raises(ImageError, match="corrupt or truncated"):
        inspect_image(jpeg[:300])


def test_random_bytes_inside_the_image_data_are_refused(jpeg: bytes) -> None:
    data = bytearray(jpeg)
    start = len(data) // 2
    data[start : start + 2048] = random.Random(1).randbytes(2048)
    with pytest.raises(ImageError, match="unexpected marker"):
        inspect_image(bytes(data))


def test_never_accepts_what_a_decode_refuses(jpeg: bytes) -> None:
    """Damaged copies of one photo: whatever a full decode refuses, the check refuses."""
    rng = random.Random(7)
    scan = jpeg.find(b"\xff\xda") + 20
    refused_by_decode = 0
    for trial in range(60):
        data = bytearray(jpeg)
        if trial % 3 == 0:
            data = data[: rng.randrange(scan, len(data) - 1)]
        elif trial % 3 == 1:
            where = rng.randrange(scan, len(data) - 600)
            data[where : where + 512] = rng.randbytes(512)
        else:
            for _ in range(8):
                where = rng.randrange(scan, len(data) - 2)
                data[where] ^= 1 << rng.randrange(8)
        damaged = bytes(data)
        if not _decodes(damaged):
            refused_by_decode += 1
            with pytest.raises(ImageError):
                inspect_image(damaged)
    assert refused_by_decode >= 30  # the trial really damaged most copies


def test_data_after_the_end_marker_falls_back_to_a_decode(jpeg: bytes) -> None:
    info = inspect_image(jpeg + b"camera trailer" * 10)
    assert (info.width, info.height, info.checked) == (640, 360, "decoded")


def test_progressive_jpeg_is_decoded(sample_photo: Path) -> None:
    info = inspect_image(sample_photo.read_bytes())
    assert info.checked == "decoded"
    with pytest.raises(ImageError, match="corrupt or truncated"):
        inspect_image(sample_photo.read_bytes()[:40_000])


def test_whole_png_is_checked_by_its_crcs() -> None:
    png = _encode(_photo(200, 100), "PNG")
    info = inspect_image(png)
    assert (info.width, info.height, info.mime, info.checked) == (
        200,
        100,
        "image/png",
        "structure",
    )
    with pytest.raises(ImageError, match="truncated"):
        inspect_image(png[: len(png) // 2])
    flipped = bytearray(png)
    flipped[len(png) // 2] ^= 0x10
    with pytest.raises(ImageError, match="CRC"):
        inspect_image(bytes(flipped))


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    crc = struct.pack(">I", zlib.crc32(kind + data))
    return struct.pack(">I", len(data)) + kind + data + crc


def _png_with_data(width: int, height: int, raw: bytes) -> bytes:
    """An RGB PNG declaring ``width`` x ``height`` over image data inflating to ``raw``
    (every chunk's CRC right: only the amount of data is wrong)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", ihdr)
        + _png_chunk(b"IDAT", zlib.compress(raw))
        + _png_chunk(b"IEND", b"")
    )


@pytest.mark.parametrize("mode", ["RGB", "RGBA", "L", "LA", "P", "1", "I;16"])
@pytest.mark.parametrize("interlace", [False, True])
def test_whole_pngs_of_every_kind_pass_the_data_count(mode: str, interlace: bool) -> None:
    png = _encode(_photo(53, 37).convert(mode), "PNG", interlace=interlace)
    assert inspect_image(png).checked == "structure"


def test_png_whose_data_is_missing_is_refused_without_decoding() -> None:
    # A 12247 x 12247 header over 100 bytes of data: under a 150 Mpx limit, every CRC
    # right; a decoder would need 450 MB of image memory to find out.
    bomb = _png_with_data(12247, 12247, bytes(range(100)))
    with pytest.raises(ImageError, match="holds 100 of the 449,979,274 bytes"):
        inspect_image(bomb, max_pixels=150_000_000)
    # One row short, and data that is not a deflate stream.
    row = 1 + 20 * 3
    with pytest.raises(ImageError, match="truncated"):
        inspect_image(_png_with_data(20, 10, b"\x00" * (row * 9)))
    ihdr = struct.pack(">IIBBBBB", 20, 10, 8, 2, 0, 0, 0)
    not_deflate = (
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", ihdr)
        + _png_chunk(b"IDAT", b"not a deflate stream")
        + _png_chunk(b"IEND", b"")
    )
    with pytest.raises(ImageError, match="does not inflate"):
        inspect_image(not_deflate)


def test_png_with_more_data_than_rows_goes_to_the_decoder() -> None:
    row = 1 + 20 * 3
    info = inspect_image(_png_with_data(20, 10, b"\x00" * (row * 10 + 500)))
    assert info.checked == "decoded"


def test_other_formats_are_decoded() -> None:
    info = inspect_image(_encode(_photo(64, 48), "BMP"))
    assert (info.width, info.height, info.format, info.checked) == (64, 48, "BMP", "decoded")


@pytest.mark.parametrize("side", [8_000, 100_000])
def test_declared_size_over_the_pixel_limit_is_refused_from_the_header(side: int) -> None:
    def chunk(kind: bytes, body: bytes) -> bytes:
        return (
            struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
        )

    ihdr = struct.pack(">IIBBBBB", side, side, 8, 2, 0, 0, 0)
    header = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
    header += chunk(b"IEND", b"")
    with pytest.raises(ImageError, match="pixels"):
        inspect_image(header, max_pixels=50_000_000)


@pytest.mark.parametrize("data", [b"", b"hello, not an image", b"\xff\xd8\xff"])
def test_not_an_image(data: bytes) -> None:
    with pytest.raises(ImageError):
        inspect_image(data)


def test_file_paths_name_the_file_in_errors(tmp_path: Path, jpeg: bytes) -> None:
    path = tmp_path / "cut.jpg"
    path.write_bytes(jpeg[: len(jpeg) // 2])
    with pytest.raises(ImageError, match=r"cut\.jpg: corrupt or truncated"):
        inspect_image(path)
    with pytest.raises(ImageError, match="file not found"):
        inspect_image(tmp_path / "missing.jpg")


def test_check_structure_leaves_unknown_formats_to_the_caller(jpeg: bytes) -> None:
    assert check_structure(jpeg, "JPEG") is True
    assert check_structure(b"GIF89a", "GIF") is False


def test_twelve_bit_and_short_frame_headers(jpeg: bytes) -> None:
    sof = jpeg.find(b"\xff\xc0")
    twelve_bit = bytearray(jpeg)
    twelve_bit[sof + 4] = 12
    assert check_structure(bytes(twelve_bit), "JPEG") is False  # a decode decides
    short = jpeg[: sof + 2] + b"\x00\x02" + jpeg[sof + 4 :]
    with pytest.raises(ImageError, match="too short"):
        check_structure(short, "JPEG")


def _verdict(data: bytes, image_format: str) -> tuple[str, str]:
    """(structure check, inspection): "whole", "undecided"/"image" or "refused"."""
    try:
        structure = "whole" if check_structure(data, image_format) else "undecided"
    except ImageError as exc:
        assert "\n" not in str(exc)
        structure = "refused"
    try:
        inspect_image(data)
        inspection = "image"
    except ImageError as exc:
        assert "\n" not in str(exc)
        inspection = "refused"
    return structure, inspection


def test_random_headers_give_one_line_errors_not_crashes() -> None:
    """Garbage after a JPEG or PNG signature is refused with a one-line ImageError
    (anything else raised fails the test), never taken for a whole image."""
    rng = random.Random(3)
    png_signature = b"\x89PNG\r\n\x1a\n"
    for trial in range(300):
        jpeg_trial = trial % 2 == 1
        head = b"\xff\xd8" if jpeg_trial else png_signature
        data = head + rng.randbytes(rng.randrange(0, 64)) + b"\xff" * rng.randrange(0, 4)
        structure, inspection = _verdict(data, "JPEG" if jpeg_trial else "PNG")
        assert structure != "whole" and inspection == "refused", data


def _view_in_a_larger_buffer(data: bytes) -> memoryview:
    """``data`` as a view at the start of a reused buffer whose tail holds old bytes."""
    buffer = bytearray(data + b"\xff\xd9stale bytes of an earlier, longer file" * 100)
    return memoryview(buffer)[: len(data)]


def test_a_view_of_a_reused_buffer_is_checked_like_the_bytes(jpeg: bytes) -> None:
    exif = Image.Exif()
    exif[0x0112] = 6
    rotated = _encode(Image.open(io.BytesIO(jpeg)), "JPEG", exif=exif.tobytes(), quality=90)
    png = _encode(_photo(64, 48), "PNG")
    tiff = _encode(_photo(64, 48), "TIFF")
    for data in (jpeg, rotated, png, tiff, jpeg + b"trailer" * 5):
        assert inspect_image(_view_in_a_larger_buffer(data)) == inspect_image(data)
    damaged = bytearray(jpeg)
    damaged[len(jpeg) // 2 : len(jpeg) // 2 + 2048] = random.Random(1).randbytes(2048)
    for broken in (jpeg[: len(jpeg) // 2], bytes(damaged), png[:-20], tiff[: len(tiff) // 2]):
        with pytest.raises(ImageError) as from_bytes:
            inspect_image(broken)
        with pytest.raises(ImageError) as from_view:
            inspect_image(_view_in_a_larger_buffer(broken))
        assert str(from_view.value) == str(from_bytes.value)
