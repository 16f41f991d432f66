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
them in one step; the encoder's BatchNorms are folded into its convolutions. Which
precision and memory layout the encoder runs in is measured the first time a path
meets an input shape on a machine and remembered per device model and shape
(``ml.inference_plan``): fp32 contiguous or channels-last everywhere, bf16 too where
the hardware has bf16 units (AMX / AVX-512 BF16 on CPU, any recent GPU). The head
always runs in fp32 on pooled features, which keeps bf16 probabilities within about
0.01 of fp32.
"""

from __future__ import annotations

import contextlib
import copy
import math
import threading
import warnings
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import EllipsisType
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image
from torch import nn
from torch.fx.experimental.optimization import fuse
from torch.fx.proxy import TraceError

from ml.bundle import ModelBundle
from ml.device import device_name, pick_device
from ml.ensemble import ensemble_logits
from ml.errors import BundleError, GridError, SeagrassError
from ml.grid import Cell, grid_cells, validate_grid
from ml.image_prediction import ImagePrediction
from ml.imageio import DEFAULT_MAX_PIXELS, ImageSource, LoadedImage, load_image
from ml.inference_plan import PlanCache, Variant, candidate_variants, measure_variants, plan_key
from ml.novelty import image_novelty
from ml.options import PRECISIONS, PREDICT_FLIPS

Precision = Literal["auto", "fp32", "bf16"]
MIN_PATCH_SIZE = 32
# Cells per forward pass on the per-patch path: 8 cells of 520x578 keep activations
# under ~0.5 GB in bf16 while still being large enough to keep the matrix units busy.
DEFAULT_MAX_BATCH = 8
# Training code should resize with the same filter, so train and test inputs match.
RESIZE_FILTER = Image.Resampling.BILINEAR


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

    ``variant`` sets the encoder's precision and memory layout. With ``autocast`` the
    weights stay fp32 and autocast casts per op (what the compiler fuses best; its
    freezing pass folds BatchNorm itself); without it the encoder's BatchNorms are
    folded into the convolutions and its weights converted once (fastest in eager
    mode, in fp32 as much as in bf16).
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
        variant: Variant,
        autocast: bool = False,
    ) -> None:
        super().__init__()
        model = bundle.model
        encoder: nn.Module = copy.deepcopy(model.encoder).eval()
        if not autocast:
            # EfficientNet's same-padding branches on the input size: it cannot be traced.
            with contextlib.suppress(TraceError):
                encoder = fuse(encoder)
            if variant.dtype is not None:
                encoder = encoder.to(variant.dtype)
        self.memory_format = (
            torch.channels_last if variant.channels_last else torch.contiguous_format
        )
        self.encoder = encoder.to(memory_format=self.memory_format)
        self.head = copy.deepcopy(model.head).eval()
        mean = torch.tensor(bundle.meta.mean, dtype=torch.float32).view(1, 3, 1, 1)
        std = torch.tensor(bundle.meta.std, dtype=torch.float32).view(1, 3, 1, 1)
        # (x / 255 - mean) / std == x * scale + shift
        self.register_buffer("scale", 1.0 / (255.0 * std))
        self.register_buffer("shift", -mean / std)
        self.path = path
        self.rows = rows
        self.cols = cols
        self.dtype = variant.dtype
        self.autocast = autocast

    def normalise(self, pixels: torch.Tensor) -> torch.Tensor:
        """uint8 pixels (N, 3, H, W) -> the encoder's fp32 input, in its memory layout."""
        x = torch.addcmul(self.shift, pixels.float(), self.scale)
        return x.contiguous(memory_format=self.memory_format)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        logits: torch.Tensor = self.head(self.cell_features(pixels))
        return logits

    def cell_features(self, pixels: torch.Tensor) -> torch.Tensor:
        """The fp32 features the head classifies, one row per cell, (N, D)."""
        x = self.normalise(pixels)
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
        return pooled


class _CellFeatures(nn.Module):
    """A network's cell features as a module of its own: what ``torch.compile`` runs."""

    def __init__(self, network: InferenceNetwork) -> None:
        super().__init__()
        self.network = network

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.network.cell_features(pixels)


Shape = tuple[int, ...]


@dataclass
class _Runner:
    """One bundle prepared for inference: its networks per variant, its plan per shape."""

    name: str
    bundle: ModelBundle
    path: str
    patch_size: int | None
    # The head runs apart from the encoder (fp32, on pooled features) so the features
    # the photo's novelty is measured on come from the same pass as its logits.
    head: nn.Module
    networks: dict[tuple[Variant, bool], InferenceNetwork] = field(default_factory=dict)
    plans: dict[Shape, Variant] = field(default_factory=dict)
    timings: dict[Shape, dict[str, float]] = field(default_factory=dict)
    compiled: dict[Shape, Callable[[torch.Tensor], torch.Tensor]] = field(default_factory=dict)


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

    ``precision`` "auto" measures fp32 (both layouts) and, where the hardware has it,
    bf16 on the first input of each shape and keeps the fastest; "fp32" measures the
    two fp32 layouts only; "bf16" forces bf16. The choices live in ``plan_cache`` (a
    JSON file; default under the user's cache folder, see
    ``ml.inference_plan.default_plan_path``), so a machine measures each shape once.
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
        plan_cache: PlanCache | str | Path | None = None,
        flips: bool = PREDICT_FLIPS,
    ) -> None:
        """``patch_size``: ``...`` uses each bundle's own, None means native resolution.
        ``flips`` averages each model's logits over the photo as it is, mirrored left to
        right and upside down (three passes instead of one)."""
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
        if precision not in PRECISIONS:
            raise SeagrassError(f"unknown precision {precision!r}; expected one of {PRECISIONS}")
        self.precision: Precision = precision
        self.candidates = candidate_variants(precision, self.device)
        self.plan_cache = plan_cache if isinstance(plan_cache, PlanCache) else PlanCache(plan_cache)
        self.compile = compile
        self.flips = flips
        self.max_batch = max_batch
        self.max_pixels = max_pixels
        self._plan_lock = threading.Lock()
        self._runners = [
            _Runner(
                name=name,
                bundle=bundle,
                path=bundle.meta.inference_path,
                patch_size=bundle.meta.patch_size if patch_size is ... else patch_size,
                head=copy.deepcopy(bundle.model.head).eval().to(self.device),
            )
            for name, bundle in zip(_model_names(bundles), bundles, strict=True)
        ]

    @property
    def model_names(self) -> list[str]:
        return [runner.name for runner in self._runners]

    def describe(self) -> dict[str, object]:
        """What runs where, for logs and benchmark output."""
        return {
            "device": f"{self.device} ({device_name(self.device)})",
            "precision": self.precision,
            "compile": self.compile,
            "grid": [self.rows, self.cols],
            "models": [
                {
                    "name": r.name,
                    "path": r.path,
                    "patch_size": r.patch_size,
                    # the variant each input shape ran in, e.g. {"1x3x320x512": "fp32-..."}
                    "ran": {_shape_text(k): v.name for k, v in r.plans.items()},
                }
                for r in self._runners
            ],
        }

    def variants_used(self) -> set[str]:
        """Names of the variants the models have run in so far ("fp32-contiguous", ...)."""
        return {variant.name for runner in self._runners for variant in runner.plans.values()}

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
        return self.model_outputs(loaded)[0]

    def model_outputs(
        self, loaded: LoadedImage
    ) -> tuple[dict[str, torch.Tensor], dict[str, np.ndarray]]:
        """Each model's fp32 logits (rows * cols, C) and the photo's embedding (D,): the
        mean of the cell features its head classified (``ml.novelty``)."""
        validate_grid(self.rows, self.cols, loaded.width, loaded.height)
        cells = grid_cells(loaded.width, loaded.height, self.rows, self.cols)
        full_size = (loaded.width, loaded.height)
        logits: dict[str, torch.Tensor] = {}
        embeddings: dict[str, np.ndarray] = {}
        with torch.inference_mode():
            for runner in self._runners:
                views = self._views(runner, loaded, cells, full_size)
                out = views[0]
                logits[runner.name] = (
                    torch.stack([runner.head(v).float() for v in views]).mean(0).cpu()
                )
                # Novelty compares with training photos' features, taken unmirrored.
                embeddings[runner.name] = out.mean(dim=0).double().cpu().numpy()
        return logits, embeddings

    def _views(
        self,
        runner: _Runner,
        loaded: LoadedImage,
        cells: Sequence[Cell],
        full_size: tuple[int, int],
    ) -> list[torch.Tensor]:
        """The runner's cell features (rows * cols, D) for the photo, then (with
        ``flips``) for it mirrored left to right and upside down, each in cell order."""
        if runner.path == "whole":
            size = (
                None
                if runner.patch_size is None
                else (self.cols * runner.patch_size, self.rows * runner.patch_size)
            )
            pixels = pixels_to_tensor(whole_image_pixels(loaded.image, size), self.device)
            plain = self._run(runner, pixels)
            if not self.flips:
                return [plain]
            grid = (self.rows, self.cols, plain.shape[-1])
            across = self._run(runner, pixels.flip(-1)).view(grid).flip(1).reshape(plain.shape)
            upside = self._run(runner, pixels.flip(-2)).view(grid).flip(0).reshape(plain.shape)
            return [plain, across, upside]
        crops = patch_pixels(loaded.image, cells, full_size, runner.patch_size)
        plain = self._run_batched(runner, crops)
        if not self.flips:
            return [plain]
        # A mirrored crop is the same cell: no reordering.
        return [
            plain,
            self._run_batched(runner, crops[:, :, ::-1]),
            self._run_batched(runner, crops[:, ::-1]),
        ]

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
        logits, embeddings = self.model_outputs(loaded)
        probs = ensemble_logits(list(logits.values()))
        novelty = image_novelty(
            {r.name: (r.bundle.meta.features, embeddings[r.name]) for r in self._runners}
        )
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
            novelty=novelty,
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
        variant, measured = self._plan(runner, pixels)
        if not self.compile:
            if measured is not None:
                return measured
            return self._network(runner, variant).cell_features(pixels)
        key = tuple(pixels.shape)
        compiled = runner.compiled.get(key)
        if compiled is None:
            network = self._network(runner, variant, autocast=True)
            compiled = torch.compile(_CellFeatures(network), dynamic=False)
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
            return self._network(runner, variant).cell_features(pixels)
        return result

    def _network(
        self, runner: _Runner, variant: Variant, autocast: bool = False
    ) -> InferenceNetwork:
        key = (variant, autocast)
        network = runner.networks.get(key)
        if network is None:
            network = InferenceNetwork(
                runner.bundle,
                path=runner.path,
                rows=self.rows,
                cols=self.cols,
                variant=variant,
                autocast=autocast,
            ).to(self.device)
            runner.networks[key] = network
        return network

    def _plan(self, runner: _Runner, pixels: torch.Tensor) -> tuple[Variant, torch.Tensor | None]:
        """The variant for this input shape, and the output when choosing it ran it."""
        shape = tuple(pixels.shape)
        known = runner.plans.get(shape)
        if known is not None:
            return known, None
        with self._plan_lock:
            if shape in runner.plans:
                return runner.plans[shape], None
            key = plan_key(self.device, runner.path, shape, self.candidates)
            cached = self.plan_cache.lookup(key)
            output = None
            if cached in self.candidates:
                variant = cached
            elif len(self.candidates) == 1:
                variant = self.candidates[0]
            else:
                variant, output, seconds = measure_variants(
                    self.candidates,
                    lambda v: self._network(runner, v).cell_features(pixels),
                    lambda: _synchronize(self.device),
                )
                self.plan_cache.record(key, variant, seconds)
                runner.timings[shape] = seconds
            runner.plans[shape] = variant
            # Networks of the variants that lost are not needed for this shape any more.
            for other in [k for k in runner.networks if k[0] not in runner.plans.values()]:
                del runner.networks[other]
            return variant, output


def _shape_text(shape: Shape) -> str:
    return "x".join(str(size) for size in shape)


def _synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@contextlib.contextmanager
def _freezing() -> Iterator[None]:
    """Let inductor treat weights as constants (folds BatchNorm, prepacks weights)."""
    import torch._inductor.config as inductor_config

    with inductor_config.patch(freezing=True):
        yield
