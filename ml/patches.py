"""Turn photos into the tensors the models train on.

Two layouts, matching the two inference paths of ``ml.models``:

* whole image (SeaFeats): the photo resized so that every grid cell becomes about
  ``patch_size`` x ``patch_size`` pixels, one (3, rows*p, cols*p) tensor per image;
* per patch (SeaCLIP, SimCLR): each grid cell cropped and resized to ``patch_size``,
  a (rows*cols, 3, p, p) tensor per image in row-major order.

Tensors stay uint8 until :func:`normalize`, so a small survey fits in memory.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from ml.bundle import IMAGENET_MEAN, IMAGENET_STD
from ml.grid import grid_cells, validate_grid
from ml.imageio import load_image

RESAMPLE = Image.Resampling.BILINEAR


def pil_to_tensor(image: Image.Image) -> torch.Tensor:
    """RGB PIL image -> uint8 tensor (3, H, W)."""
    array = np.asarray(image.convert("RGB"), dtype=np.uint8)
    return torch.from_numpy(array.copy()).permute(2, 0, 1).contiguous()


def whole_image_size(
    width: int, height: int, rows: int, cols: int, patch_size: int | None
) -> tuple[int, int]:
    """(width, height) the whole image is resized to: cols*p x rows*p, or native."""
    if patch_size is None:
        return width, height
    return cols * patch_size, rows * patch_size


def whole_image_tensor(
    image: Image.Image, rows: int, cols: int, patch_size: int | None
) -> torch.Tensor:
    """The whole photo as uint8 (3, rows*p, cols*p), each cell about p x p pixels."""
    validate_grid(rows, cols, image.width, image.height)
    size = whole_image_size(image.width, image.height, rows, cols, patch_size)
    if size != image.size:
        image = image.resize(size, RESAMPLE, reducing_gap=3.0)
    return pil_to_tensor(image)


def grid_patch_tensor(image: Image.Image, rows: int, cols: int, patch_size: int) -> torch.Tensor:
    """Every grid cell cropped and resized to p x p: uint8 (rows*cols, 3, p, p).

    Cropping before resizing keeps each patch's pixels its own (a resize with a box
    would blend in pixels of the neighbouring cells).
    """
    cells = grid_cells(image.width, image.height, rows, cols)
    patches = [
        pil_to_tensor(image.crop(cell.box()).resize((patch_size, patch_size), RESAMPLE))
        for cell in cells
    ]
    return torch.stack(patches)


def load_whole_image(
    path: str | Path, rows: int, cols: int, patch_size: int | None
) -> torch.Tensor:
    """Decode ``path`` (reduced-scale JPEG decode when it suffices) to the whole layout."""
    reduce = None if patch_size is None else (cols * patch_size, rows * patch_size)
    loaded = load_image(path, reduce_to=reduce)
    return whole_image_tensor(loaded.image, rows, cols, patch_size)


def load_grid_patches(path: str | Path, rows: int, cols: int, patch_size: int) -> torch.Tensor:
    """Decode ``path`` to its grid patches, (rows*cols, 3, p, p) uint8."""
    loaded = load_image(path, reduce_to=(cols * patch_size, rows * patch_size))
    return grid_patch_tensor(loaded.image, rows, cols, patch_size)


def load_many(
    paths: Sequence[str | Path],
    loader: Callable[[Path], torch.Tensor],
    on_image: Callable[[int, int], None] | None = None,
) -> list[torch.Tensor]:
    """Apply ``loader`` to every path; ``on_image(done, total)`` after each one."""
    tensors = []
    for index, path in enumerate(paths):
        tensors.append(loader(Path(path)))
        if on_image is not None:
            on_image(index + 1, len(paths))
    return tensors


def normalize(
    batch: torch.Tensor,
    mean: Sequence[float] = IMAGENET_MEAN,
    std: Sequence[float] = IMAGENET_STD,
) -> torch.Tensor:
    """uint8 (or 0..1 float) images (..., 3, H, W) -> normalised float32."""
    values = batch.float()
    if batch.dtype == torch.uint8:
        values = values / 255.0
    shape = (3, 1, 1)
    mean_t = torch.tensor(mean, dtype=values.dtype, device=values.device).view(shape)
    std_t = torch.tensor(std, dtype=values.dtype, device=values.device).view(shape)
    return (values - mean_t) / std_t
