"""Run one or more model bundles over survey photos and ensemble their patch grids.

``Predictor`` loads its bundles onto a device once and reuses them (and, with
``compile=True``, their compiled graphs) for every image. Each bundle runs on the
inference path it was trained with (``meta.inference_path``):

* ``whole``: the photo is resized to ``rows*ps x cols*ps`` (or kept at native size when
  the patch size is None), goes through the encoder once, and the layer-4 feature map
  is average-pooled per grid cell.
* ``patch``: every grid cell is cropped and resized to ``ps x ps`` (native: to the size
  of the largest cell) and the cells are classified alone, in batches.

The fast path keeps pixels as uint8 until they are on the device, then normalises
them in one step; the encoder runs channels-last in bf16 where the hardware has bf16
units (AMX / AVX-512 BF16 on CPU, any recent GPU) and in fp32 otherwise. The head
always runs in fp32 on pooled features, which keeps bf16 probabilities within about
0.01 of fp32.
"""

from __future__ import annotations

import contextlib
import copy
import math
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import EllipsisType
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch import nn

from ml.bundle import ModelBundle
from ml.device import autocast_dtype, pick_device
from ml.ensemble import ensemble_logits
from ml.errors import BundleError, GridError, SeagrassError
from ml.grid import Cell, grid_cells, validate_grid
from ml.imageio import DEFAULT_MAX_PIXELS, ImageSource, LoadedImage, load_image
from ml.options import PRECISIONS
from ml.prediction import ImagePrediction

Precision = Literal["auto", "fp32", "bf16"]
MIN_PATCH_SIZE = 32
# Cells per forward pass on the per-patch path: 8 cells of 520x578 keep activations
# under ~0.5 GB in bf16 while still being large enough to keep the matrix units busy.
DEFAULT_MAX_BATCH = 8
# Training code should resize with the same filter, so train and test inputs match.
RESIZE_FILTER = Image.Resampling.BILINEAR


def resolve_dtype(precision: str, device: torch.device) -> torch.dtype | None:
    """The reduced precision to run the encoder in, or None for plain fp32."""
    if precision not in PRECISIONS:
        raise SeagrassError(f"unknown precision {precision!r}; expected one of {PRECISIONS}")
    if precision == "fp32":
        return None
    if precision == "bf16":
        return torch.bfloat16
    return autocast_dtype(device)


def whole_image_pixels(image: Image.Image, size: tuple[int, int] | None) -> np.ndarray:
    """(H, W, 3) uint8 of the whole image, resized to ``size`` (width, height) if given."""
    if size is not None and image.size != size:
        image = image.resize(size, RESIZE_FILTER)
    return np.asarray(image)


def patch_pixels(
    image: Image.Image,
    cells: Sequence[Cell],
    full_size: tuple[int, int],
    patch_size: int | None,
) -> np.ndarray:
    """(N, h, w, 3) uint8 crops of ``cells`` (boxes in ``full_size`` pixels).

    ``image`` may have been decoded at a reduced scale; boxes are scaled to it. With a
    patch size every crop becomes ``ps x ps``; without one (native resolution) crops
    keep their size, and are resized to the largest cell when cells differ by a pixel.
    """
    scale_x = image.width / full_size[0]
    scale_y = image.height / full_size[1]
    if patch_size is not None:
        out_w = out_h = patch_size
    else:
        out_w = max(round(cell.w * scale_x) for cell in cells)
        out_h = max(round(cell.h * scale_y) for cell in cells)
    array = np.asarray(image)
    crops = np.empty((len(cells), out_h, out_w, 3), dtype=np.uint8)
    for index, cell in enumerate(cells):
        box = (
            cell.x * scale_x,
            cell.y * scale_y,
            (cell.x + cell.w) * scale_x,
            (cell.y + cell.h) * scale_y,
        )
        x0, y0, x1, y1 = (round(value) for value in box)
        if (x1 - x0, y1 - y0) == (out_w, out_h) and all(
            abs(a - b) < 1e-6 for a, b in zip((x0, y0, x1, y1), box, strict=True)
        ):
            crops[index] = array[y0:y1, x0:x1]  # exact crop: a copy, no resampling
        else:
            crops[index] = np.asarray(image.resize((out_w, out_h), RESIZE_FILTER, box=box))
    return crops


def pixels_to_tensor(pixels: np.ndarray, device: torch.device) -> torch.Tensor:
    """uint8 (H, W, 3) or (N, H, W, 3) -> uint8 (N, 3, H, W) tensor in channels-last.

    A HWC array already is channels-last memory, so this is a view plus one transfer.
    """
    if pixels.ndim == 3:
        pixels = pixels[None]
    with warnings.catch_warnings():
        # Arrays from PIL are read-only; the tensor is only read, never written.
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        tensor = torch.from_numpy(np.ascontiguousarray(pixels)).permute(0, 3, 1, 2)
    return tensor.to(device, non_blocking=True)


class InferenceNetwork(nn.Module):
    """Normalise uint8 pixels and run one inference path; fp32 logits (N, C).

    ``dtype`` is the encoder's reduced precision (None: fp32). With ``autocast`` the
    weights stay fp32 and autocast casts per op (what the compiler fuses best);
    without it the encoder's BatchNorms are folded into the convolutions and its
    weights converted once (fastest in eager mode).
    """

    scale: torch.Tensor
    shift: torch.Tensor

    def __init__(
        self,
        bundle: ModelBundle,
        *,
        path: str,
        rows: int,
        cols: int,
        dtype: torch.dtype | None,
        autocast: bool,
    ) -> None:
        super().__init__()
        model = bundle.model
        encoder: nn.Module = copy.deepcopy(model.encoder).eval()
        if dtype is not None and not autocast:
            from torch.fx.experimental.optimization import fuse
            from torch.fx.proxy import TraceError

            try:
                encoder = fuse(encoder).to(dtype)
            except TraceError:  # EfficientNet's same-padding branches on input size
                encoder = encoder.to(dtype)
        self.encoder = encoder.to(memory_format=torch.channels_last)
        self.head = copy.deepcopy(model.head).eval()
        mean = torch.tensor(bundle.meta.mean, dtype=torch.float32).view(1, 3, 1, 1)
        std = torch.tensor(bundle.meta.std, dtype=torch.float32).view(1, 3, 1, 1)
        # (x / 255 - mean) / std == x * scale + shift
        self.register_buffer("scale", 1.0 / (255.0 * std))
        self.register_buffer("shift", -mean / std)
        self.path = path
        self.rows = rows
        self.cols = cols
        self.dtype = dtype
        self.autocast = autocast

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        x = torch.addcmul(self.shift, pixels.float(), self.scale)
        if self.dtype is None:
            features = self.encoder(x)
        elif self.autocast:
            with torch.autocast(x.device.type, dtype=self.dtype):
                features = self.encoder(x)
        else:
            features = self.encoder(x.to(self.dtype))
        features = features.float()
        if self.path == "whole":
            pooled = F.adaptive_avg_pool2d(features, (self.rows, self.cols))
            pooled = pooled.permute(0, 2, 3, 1).reshape(-1, features.shape[1])
        else:
            pooled = features.mean(dim=(2, 3))
        logits: torch.Tensor = self.head(pooled)
        return logits


@dataclass
class _Runner:
    """One bundle prepared for inference."""

    name: str
    bundle: ModelBundle
    path: str
    patch_size: int | None
    network: InferenceNetwork
    compiled: dict[tuple[int, ...], Callable[[torch.Tensor], torch.Tensor]]


@dataclass
class PredictResult:
    """One image's outcome from ``Predictor.predict_many``."""

    source: ImageSource | LoadedImage
    name: str
    loaded: LoadedImage
    prediction: ImagePrediction


def _model_names(bundles: Sequence[ModelBundle]) -> list[str]:
    names: list[str] = []
    for bundle in bundles:
        base = bundle.meta.kind
        name, count = base, 1
        while name in names:
            count += 1
            name = f"{base}-{count}"
        names.append(name)
    return names


def _source_name(source: ImageSource | LoadedImage) -> str:
    if isinstance(source, str | Path):
        return str(source)
    return "image"


class Predictor:
    """Ensemble predictions for photos from bundles loaded once onto a device.

    Build one per set of models and reuse it: with ``compile=True`` the first image of
    each input shape compiles (tens of seconds on a small CPU), later ones reuse the
    graph. torch's own compile cache is per process and bounded (8 graphs per code
    object), so making many short-lived compiled Predictors falls back to eager.
    """

    def __init__(
        self,
        bundles: Sequence[ModelBundle],
        *,
        device: str | torch.device | None = None,
        rows: int | None = None,
        cols: int | None = None,
        patch_size: int | EllipsisType | None = ...,
        precision: Precision = "auto",
        compile: bool = False,
        max_batch: int = DEFAULT_MAX_BATCH,
        max_pixels: int = DEFAULT_MAX_PIXELS,
    ) -> None:
        """``patch_size``: ``...`` uses each bundle's own, None means native resolution."""
        if not bundles:
            raise BundleError("prediction needs at least one model bundle")
        classes = bundles[0].meta.classes
        for bundle in bundles[1:]:
            if bundle.meta.classes != classes:
                raise BundleError(
                    "models in an ensemble must share one class list, got "
                    f"{classes} and {bundle.meta.classes}"
                )
        self.classes: list[str] = list(classes)
        self.rows = bundles[0].meta.rows if rows is None else rows
        self.cols = bundles[0].meta.cols if cols is None else cols
        validate_grid(self.rows, self.cols)
        if (
            patch_size is not ...
            and patch_size is not None
            and (not isinstance(patch_size, int) or patch_size < MIN_PATCH_SIZE)
        ):
            raise GridError(f"patch size must be at least {MIN_PATCH_SIZE} px, got {patch_size}")
        if max_batch < 1:
            raise ValueError(f"max_batch must be at least 1, got {max_batch}")
        try:
            self.device = pick_device(str(device) if device is not None else None)
        except RuntimeError as exc:
            raise SeagrassError(f"unknown device {device!r}: {exc}") from exc
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise SeagrassError(f"device {device!r} requested but CUDA is not available")
        self.dtype = resolve_dtype(precision, self.device)
        self.compile = compile
        self.max_batch = max_batch
        self.max_pixels = max_pixels
        self._runners: list[_Runner] = []
        for name, bundle in zip(_model_names(bundles), bundles, strict=True):
            size = bundle.meta.patch_size if patch_size is ... else patch_size
            network = InferenceNetwork(
                bundle,
                path=bundle.meta.inference_path,
                rows=self.rows,
                cols=self.cols,
                dtype=self.dtype,
                autocast=compile,
            ).to(self.device)
            self._runners.append(
                _Runner(
                    name=name,
                    bundle=bundle,
                    path=bundle.meta.inference_path,
                    patch_size=size,
                    network=network,
                    compiled={},
                )
            )

    @property
    def model_names(self) -> list[str]:
        return [runner.name for runner in self._runners]

    def describe(self) -> dict[str, object]:
        """What runs where, for logs and benchmark output."""
        return {
            "device": str(self.device),
            "precision": "fp32" if self.dtype is None else str(self.dtype).removeprefix("torch."),
            "compile": self.compile,
            "grid": [self.rows, self.cols],
            "models": [
                {"name": r.name, "path": r.path, "patch_size": r.patch_size} for r in self._runners
            ],
        }

    def decode_size(self) -> tuple[int, int] | None:
        """Smallest decoded (width, height) that serves every model; None: full size."""
        if any(runner.patch_size is None for runner in self._runners):
            return None
        side = max(runner.patch_size or 0 for runner in self._runners)
        return (self.cols * side, self.rows * side)

    def load(self, source: ImageSource) -> LoadedImage:
        """Decode ``source``, at reduced scale (JPEG draft) when the models allow it."""
        return load_image(source, max_pixels=self.max_pixels, reduce_to=self.decode_size())

    def model_logits(self, loaded: LoadedImage) -> dict[str, torch.Tensor]:
        """Each model's fp32 logits, (rows * cols, C) on the CPU, keyed by model name."""
        validate_grid(self.rows, self.cols, loaded.width, loaded.height)
        cells = grid_cells(loaded.width, loaded.height, self.rows, self.cols)
        full_size = (loaded.width, loaded.height)
        logits: dict[str, torch.Tensor] = {}
        with torch.inference_mode():
            for runner in self._runners:
                if runner.path == "whole":
                    size = (
                        None
                        if runner.patch_size is None
                        else (self.cols * runner.patch_size, self.rows * runner.patch_size)
                    )
                    pixels = whole_image_pixels(loaded.image, size)
                    out = self._run(runner, pixels_to_tensor(pixels, self.device))
                else:
                    crops = patch_pixels(loaded.image, cells, full_size, runner.patch_size)
                    out = self._run_batched(runner, crops)
                logits[runner.name] = out.float().cpu()
        return logits

    def predict(
        self, source: LoadedImage | ImageSource, *, name: str | None = None
    ) -> ImagePrediction:
        """The ensemble prediction for one photo (a path, bytes or a decoded image)."""
        loaded = source if isinstance(source, LoadedImage) else self.load(source)
        return self._prediction(loaded, name if name is not None else _source_name(source))

    def predict_many(
        self,
        sources: Iterable[ImageSource | LoadedImage],
        *,
        on_error: Callable[[ImageSource | LoadedImage, SeagrassError], None] | None = None,
    ) -> Iterator[PredictResult]:
        """Predict each source in turn; bad ones go to ``on_error`` (or raise if None)."""
        for source in sources:
            try:
                loaded = source if isinstance(source, LoadedImage) else self.load(source)
                prediction = self._prediction(loaded, _source_name(source))
            except SeagrassError as exc:
                if on_error is None:
                    raise
                on_error(source, exc)
                continue
            yield PredictResult(
                source=source, name=prediction.image, loaded=loaded, prediction=prediction
            )

    def _prediction(self, loaded: LoadedImage, name: str) -> ImagePrediction:
        try:
            validate_grid(self.rows, self.cols, loaded.width, loaded.height)
        except GridError as exc:
            raise GridError(f"{name}: {exc}") from exc
        logits = self.model_logits(loaded)
        probs = ensemble_logits(list(logits.values()))
        return ImagePrediction(
            image=name,
            width=loaded.width,
            height=loaded.height,
            rows=self.rows,
            cols=self.cols,
            classes=list(self.classes),
            cells=grid_cells(loaded.width, loaded.height, self.rows, self.cols),
            probs=probs.numpy().astype(np.float64),
            model_probs={key: torch.softmax(value, dim=1).numpy() for key, value in logits.items()},
        )

    def _run_batched(self, runner: _Runner, crops: np.ndarray) -> torch.Tensor:
        count = crops.shape[0]
        chunks = math.ceil(count / self.max_batch)
        size = math.ceil(count / chunks)
        outputs = []
        for start in range(0, count, size):
            chunk = crops[start : start + size]
            real = chunk.shape[0]
            if self.compile and real < size:
                # Pad to the common chunk size so one compiled graph serves every chunk.
                pad = np.zeros((size - real, *chunk.shape[1:]), dtype=np.uint8)
                chunk = np.concatenate([chunk, pad])
            outputs.append(self._run(runner, pixels_to_tensor(chunk, self.device))[:real])
        return torch.cat(outputs)

    def _run(self, runner: _Runner, pixels: torch.Tensor) -> torch.Tensor:
        if not self.compile:
            return runner.network(pixels)
        key = tuple(pixels.shape)
        compiled = runner.compiled.get(key)
        if compiled is None:
            compiled = torch.compile(runner.network, dynamic=False)
            runner.compiled[key] = compiled
        try:
            with _freezing():
                result: torch.Tensor = compiled(pixels)
        except Exception as exc:  # no C compiler, unsupported op...: eager still works
            warnings.warn(
                f"torch.compile failed ({type(exc).__name__}: {exc}); running uncompiled",
                RuntimeWarning,
                stacklevel=2,
            )
            self.compile = False
            for item in self._runners:
                item.compiled.clear()
            return runner.network(pixels)
        return result


@contextlib.contextmanager
def _freezing() -> Iterator[None]:
    """Let inductor treat weights as constants (folds BatchNorm, prepacks weights)."""
    import torch._inductor.config as inductor_config

    with inductor_config.patch(freezing=True):
        yield
