"""Export a model bundle to ONNX, so a script with onnxruntime alone can run it.

The graph computes what ``ml.predictor.Predictor`` computes for the bundle, from the
same uint8 pixels the predictor feeds its network, in fp32:

* input ``pixels``: uint8, (N, H, W, 3), the layout numpy gives for a PIL image;
  normalisation (the bundle's mean and std) happens inside the graph;
* ``whole`` path: one image resized to ``cols*ps x rows*ps`` (N = 1, or several
  images of that size); the encoder's feature map is average-pooled per grid cell
  exactly as ``adaptive_avg_pool2d`` pools it;
* ``patch`` path: every grid cell resized to ``ps x ps`` (N = rows*cols for an image);
* outputs ``logits`` and ``probs``: (N*rows*cols, C) for ``whole``, (N, C) for
  ``patch``, cells in row-major order. ``probs`` is what the predictor reports for
  the model alone: the softmax of the logits standardised per cell (``ml.ensemble``),
  so one model's numbers sit on the same scale as the ensemble's.

Resizing stays outside the graph: the predictor resizes with Pillow's bilinear filter
(antialiased when shrinking), which no ONNX operator reproduces. ``docs/onnx.md``
shows the few lines of Pillow that prepare the input as the predictor does. The
metadata (``custom_metadata_map`` in onnxruntime; every value JSON) carries the grid,
input size, normalisation, classes and inference path.
"""

from __future__ import annotations

import io
import json
import logging
import math
import warnings
from contextlib import redirect_stdout
from pathlib import Path
from typing import Any

import torch

from ml.atomic import atomic_output
from ml.bundle import ModelBundle, file_sha256, load_bundle
from ml.ensemble import standardise_logits
from ml.errors import SeagrassError
from ml.inference_plan import Variant
from ml.predictor import InferenceNetwork

ONNX_FORMAT = "seagrass-onnx"
ONNX_FORMAT_VERSION = 1
OPSET = 18
INPUT_NAME = "pixels"
OUTPUT_NAMES = ("logits", "probs")
# fp32, NCHW: the variant whose numbers every other variant is measured against.
_REFERENCE_VARIANT = Variant(None, channels_last=False)


class OnnxExportError(SeagrassError):
    """A bundle could not be exported."""


class UnsupportedModel(OnnxExportError):
    """The bundle cannot be expressed as one fixed-size graph (native resolution)."""


class ExporterMissing(OnnxExportError):
    """The onnx / onnxscript packages torch's exporter writes through are not installed."""


def adaptive_pool_matrix(size: int, bins: int) -> torch.Tensor:
    """(bins, size) averaging weights of ``adaptive_avg_pool2d`` along one axis.

    Bin i averages indices floor(i*size/bins) .. ceil((i+1)*size/bins) - 1, which is
    how torch splits an axis whatever the sizes (bins may overlap when they do not
    divide it). ONNX's own pooling only covers the evenly dividing case.
    """
    weights = torch.zeros(bins, size)
    for index in range(bins):
        start = (index * size) // bins
        stop = math.ceil((index + 1) * size / bins)
        weights[index, start:stop] = 1.0 / (stop - start)
    return weights


def input_shape(bundle: ModelBundle) -> tuple[int, int, int, int]:
    """(N, H, W, 3) of one image's input; raises OnnxExportError for native bundles."""
    meta = bundle.meta
    side = meta.patch_size
    if side is None:
        raise UnsupportedModel(
            "this model runs at native resolution (no patch size), so its input size "
            "changes with every photo; ONNX export needs a model trained at a fixed "
            "patch size"
        )
    if meta.inference_path == "whole":
        return (1, meta.rows * side, meta.cols * side, 3)
    return (meta.rows * meta.cols, side, side, 3)


class OnnxNetwork(InferenceNetwork):
    """The predictor's fp32 network over NHWC uint8 pixels, with exportable pooling."""

    pool_rows: torch.Tensor
    pool_cols: torch.Tensor

    def __init__(self, bundle: ModelBundle) -> None:
        meta = bundle.meta
        super().__init__(
            bundle,
            path=meta.inference_path,
            rows=meta.rows,
            cols=meta.cols,
            variant=_REFERENCE_VARIANT,
        )
        self.eval()
        _, height, width, _ = input_shape(bundle)
        with torch.no_grad():
            feature_map = self.encoder(torch.zeros(1, 3, height, width))
        feature_h, feature_w = feature_map.shape[-2:]
        self.register_buffer("pool_rows", adaptive_pool_matrix(int(feature_h), meta.rows))
        self.register_buffer("pool_cols", adaptive_pool_matrix(int(feature_w), meta.cols).T)

    def forward(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # type: ignore[override]
        features = self.encoder(self.normalise(pixels.permute(0, 3, 1, 2)))
        if self.path == "whole":
            # (N, D, h, w) -> (N, D, rows, cols): the cells' means, one matmul per axis.
            pooled = self.pool_rows @ features @ self.pool_cols
            pooled = pooled.permute(0, 2, 3, 1).reshape(-1, features.shape[1])
        else:
            pooled = features.mean(dim=(2, 3))
        logits: torch.Tensor = self.head(pooled)
        # The probabilities the predictor gives for this model alone (an ensemble of one).
        return logits, torch.softmax(standardise_logits(logits), dim=1)


def onnx_metadata(bundle: ModelBundle, *, source_sha256: str | None = None) -> dict[str, str]:
    """What a script needs besides the weights, each value as JSON text."""
    meta = bundle.meta
    _, height, width, _ = input_shape(bundle)
    values: dict[str, Any] = {
        "format": ONNX_FORMAT,
        "format_version": ONNX_FORMAT_VERSION,
        "kind": meta.kind,
        "backbone": meta.backbone,
        "classes": list(meta.classes),
        "rows": meta.rows,
        "cols": meta.cols,
        "patch_size": meta.patch_size,
        "inference_path": meta.inference_path,
        # What the input of one image is: (height, width) of each array fed.
        "input_size": [height, width],
        "input_layout": "NHWC uint8 RGB",
        "resize": "bilinear (Pillow)",
        # Applied inside the graph: (pixel / 255 - mean) / std per channel.
        "mean": list(meta.mean),
        "std": list(meta.std),
        "trained": bool(meta.provenance.get("trained", True)),
    }
    if source_sha256 is not None:
        values["bundle_sha256"] = source_sha256
    return {key: json.dumps(value) for key, value in values.items()}


def export_onnx(bundle: ModelBundle, out: str | Path, *, source_sha256: str | None = None) -> Path:
    """Write ``bundle`` as an ONNX file at ``out`` (atomically); return the path."""
    try:
        import onnx
    except ImportError as exc:
        raise ExporterMissing(
            "ONNX export needs the onnx and onnxscript packages: pip install 'seagrass[onnx]'"
        ) from exc
    out = Path(out)
    if out.is_dir():
        raise OnnxExportError(f"{out} is a folder; give the ONNX file's name")
    network = OnnxNetwork(bundle).eval()
    example = torch.zeros(input_shape(bundle), dtype=torch.uint8)
    batch = torch.export.Dim("batch", min=1, max=4096)
    try:
        with warnings.catch_warnings(), redirect_stdout(io.StringIO()), _quiet_exporter():
            warnings.simplefilter("ignore")
            program = torch.onnx.export(
                network,
                (example,),
                input_names=[INPUT_NAME],
                output_names=list(OUTPUT_NAMES),
                opset_version=OPSET,
                dynamic_shapes=({0: batch},),
                dynamo=True,
                verbose=False,
            )
    except ImportError as exc:
        raise ExporterMissing(
            f"ONNX export needs the onnxscript package ({exc}): pip install 'seagrass[onnx]'"
        ) from exc
    except Exception as exc:  # the exporter raises many types; none is the user's input
        raise OnnxExportError(f"the model could not be exported to ONNX: {exc}") from exc
    if program is None:
        raise OnnxExportError("the ONNX exporter returned no model")
    model = program.model_proto
    model.doc_string = (
        f"seagrass {bundle.meta.kind} model: {bundle.meta.rows} x {bundle.meta.cols} grid, "
        f"classes {', '.join(bundle.meta.classes)}"
    )
    for key, value in onnx_metadata(bundle, source_sha256=source_sha256).items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.checker.check_model(model)
    return _write_atomically(model.SerializeToString(), out)


def export_bundle_file(bundle_path: str | Path, out: str | Path) -> Path:
    """Read a bundle file and export it (its SHA-256 goes into the metadata)."""
    bundle = load_bundle(bundle_path)
    return export_onnx(bundle, out, source_sha256=file_sha256(bundle_path))


def _write_atomically(data: bytes, path: Path) -> Path:
    with atomic_output(path) as handle:
        handle.write(data)
    return path


class _quiet_exporter:
    """Silence the exporter's progress logging (it reports every pass at INFO)."""

    _names = ("torch.onnx", "onnxscript", "torch.export")

    def __enter__(self) -> None:
        self._levels = {name: logging.getLogger(name).level for name in self._names}
        for name in self._names:
            logging.getLogger(name).setLevel(logging.ERROR)

    def __exit__(self, *exc: object) -> None:
        for name, level in self._levels.items():
            logging.getLogger(name).setLevel(level)
