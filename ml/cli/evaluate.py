"""``evaluate``: score models (or the naive baseline) against patch-level truth.

Three ways to score, each printing the per-class table and, with ``--out``, a JSON
report:

* ``--patches DIR``: a DeepSeagrass-style patch test set (``DIR/<Class>/*.png``, each
  file one patch); each patch is predicted as a 1 x 1 grid.
* ``--images DIR --labels cells.csv``: whole images predicted on the grid, scored on
  every cell the CSV labels (cells it leaves out are not scored). CSV keys are matched
  to files as ml.labels describes.
* ``--images DIR --labels cells.csv --naive``: the naive baseline, no model: every cell
  gets its image's folder label (``DIR/<Class>/...``). A weakly supervised model has
  to beat it.

Images that cannot be decoded are reported and skipped; the exit status is then 1.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from ml.bundle import ModelBundle, file_sha256, load_bundle
from ml.datasets import BACKGROUND, default_class_order, scan_images, scan_labelled_folder
from ml.errors import SeagrassError
from ml.labels import CellLabels, match_images, read_cell_labels
from ml.metrics import Report, classification_report, cover_error, percent_cover
from ml.predict import PRECISIONS, Predictor
from ml.prediction import ImagePrediction

# Missing CSV images are listed in the error up to this many, to keep it one line.
MAX_LISTED = 5


@dataclass
class Evaluation:
    """Truth and predicted class indices for every scored patch, and what was skipped."""

    mode: str
    classes: list[str]
    y_true: np.ndarray
    y_pred: np.ndarray
    images: int
    skipped: list[str] = field(default_factory=list)
    # Mean absolute percent-cover error per class over images (whole-image modes).
    cover_error: dict[str, float] | None = None

    def report(self) -> Report:
        return classification_report(self.y_true, self.y_pred, self.classes)

    def to_dict(self) -> dict[str, Any]:
        data: dict[str, Any] = {
            "mode": self.mode,
            "images": self.images,
            "scored_patches": int(self.y_true.size),
            "skipped": list(self.skipped),
            "report": self.report().to_dict(),
        }
        if self.cover_error is not None:
            data["cover_error"] = dict(self.cover_error)
        return data


def _progress(items: Sequence[Any], what: str) -> Iterable[Any]:
    # disable=None: a bar only when stderr is a terminal, so logs and tests stay clean.
    return tqdm(items, desc=what, unit="img", file=sys.stderr, disable=None, leave=False)


def _missing_error(missing: Sequence[str], labels_csv: Path, root: Path) -> SeagrassError:
    listed = ", ".join(missing[:MAX_LISTED]) + (", ..." if len(missing) > MAX_LISTED else "")
    return SeagrassError(
        f"{len(missing)} image(s) in {labels_csv} not found under {root}: {listed}"
    )


def _check_grid(labels: CellLabels, rows: int, cols: int, labels_csv: Path) -> None:
    for key, cells in labels.items():
        for row, col in cells:
            if row >= rows or col >= cols:
                raise SeagrassError(
                    f"{labels_csv}: {key} has a label for row {row} col {col}, outside the "
                    f"{rows} x {cols} grid; pass --rows and --cols to match the labels"
                )


class _CoverErrors:
    """Accumulates per-image percent-cover errors over the labelled cells."""

    def __init__(self, classes: Sequence[str]) -> None:
        self.classes = list(classes)
        self.errors: list[np.ndarray] = []

    def add(self, true: np.ndarray, pred: np.ndarray) -> None:
        count = len(self.classes)
        self.errors.append(cover_error(percent_cover(pred, count), percent_cover(true, count)))

    def mean(self) -> dict[str, float] | None:
        if not self.errors:
            return None
        means = np.mean(self.errors, axis=0)
        return {name: float(value) for name, value in zip(self.classes, means, strict=True)}


def score_patch_set(predictor: Predictor, root: Path) -> Evaluation:
    """Score a ``root/<Class>/*`` patch set; ``predictor`` should use a 1 x 1 grid."""
    if (predictor.rows, predictor.cols) != (1, 1):
        raise SeagrassError("a patch test set is scored on a 1 x 1 grid")
    classes, records = scan_labelled_folder(root, predictor.classes)
    truth = {record.path: classes.index(record.label or "") for record in records}
    skipped: list[str] = []
    y_true: list[int] = []
    y_pred: list[int] = []
    results = predictor.predict_many(
        _progress([record.path for record in records], "patches"),
        on_error=lambda source, exc: skipped.append(str(exc)),
    )
    for result in results:
        y_true.append(truth[Path(str(result.source))])
        y_pred.append(int(result.prediction.labels[0]))
    return Evaluation(
        mode="patches",
        classes=classes,
        y_true=np.asarray(y_true, dtype=np.int64),
        y_pred=np.asarray(y_pred, dtype=np.int64),
        images=len(y_true),
        skipped=skipped,
    )


def score_images(predictor: Predictor, root: Path, labels_csv: Path) -> Evaluation:
    """Score whole-image grid predictions on the cells that ``labels_csv`` labels."""
    classes = list(predictor.classes)
    labels = read_cell_labels(labels_csv, classes)
    if not labels:
        raise SeagrassError(f"{labels_csv} labels no cells")
    _check_grid(labels, predictor.rows, predictor.cols, labels_csv)
    paths = [record.path for record in scan_images(root)]
    matched, missing = match_images(labels, paths, root)
    if missing:
        raise _missing_error(missing, labels_csv, root)
    keys = list(matched)
    key_of = {matched[key]: key for key in keys}
    skipped: list[str] = []
    y_true: list[int] = []
    y_pred: list[int] = []
    covers = _CoverErrors(classes)
    results = predictor.predict_many(
        _progress([matched[key] for key in keys], "images"),
        on_error=lambda source, exc: skipped.append(str(exc)),
    )
    scored = 0
    for result in results:
        cells = labels[key_of[Path(str(result.source))]]
        predicted = _cell_labels(result.prediction, cells)
        true = np.asarray(list(cells.values()), dtype=np.int64)
        y_true.extend(true.tolist())
        y_pred.extend(predicted.tolist())
        covers.add(true, predicted)
        scored += 1
    return Evaluation(
        mode="images",
        classes=classes,
        y_true=np.asarray(y_true, dtype=np.int64),
        y_pred=np.asarray(y_pred, dtype=np.int64),
        images=scored,
        skipped=skipped,
        cover_error=covers.mean(),
    )


def _cell_labels(prediction: ImagePrediction, cells: dict[tuple[int, int], int]) -> np.ndarray:
    grid = prediction.grid_labels()
    return np.asarray([grid[row, col] for row, col in cells], dtype=np.int64)


def score_naive(root: Path, labels_csv: Path, classes: Sequence[str] | None = None) -> Evaluation:
    """The naive baseline: every labelled cell gets its image's folder label.

    Without ``classes`` the class list is the folder names and ``Background``, sorted,
    ``Background`` first (class 0 is background even when no image is all background);
    a CSV label that is not one of them is an error.
    """
    if classes is None and root.is_dir():
        folders = {p.name for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")}
        classes = default_class_order(sorted(folders | {BACKGROUND}))
    classes, records = scan_labelled_folder(root, classes)
    labels = read_cell_labels(labels_csv, classes)
    if not labels:
        raise SeagrassError(f"{labels_csv} labels no cells")
    folder_label = {record.path: classes.index(record.label or "") for record in records}
    matched, missing = match_images(labels, list(folder_label), root)
    if missing:
        raise _missing_error(missing, labels_csv, root)
    y_true: list[int] = []
    y_pred: list[int] = []
    covers = _CoverErrors(classes)
    for key, path in matched.items():
        true = np.asarray(list(labels[key].values()), dtype=np.int64)
        predicted = np.full_like(true, folder_label[path])
        y_true.extend(true.tolist())
        y_pred.extend(predicted.tolist())
        covers.add(true, predicted)
    return Evaluation(
        mode="naive",
        classes=list(classes),
        y_true=np.asarray(y_true, dtype=np.int64),
        y_pred=np.asarray(y_pred, dtype=np.int64),
        images=len(matched),
        cover_error=covers.mean(),
    )


def _write_json(path: Path, data: dict[str, Any]) -> None:
    """Atomic write; a path that cannot be written is a one-line error."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise SeagrassError(f"cannot write {path}: {exc.strerror or exc}") from exc
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            json.dump(data, handle, indent=2)
            handle.write("\n")
        os.replace(tmp_name, path)
    except OSError as exc:
        Path(tmp_name).unlink(missing_ok=True)
        raise SeagrassError(f"cannot write {path}: {exc.strerror or exc}") from exc
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise


def _classes_arg(text: str) -> list[str]:
    return [name.strip() for name in text.split(",") if name.strip()]


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "evaluate",
        help="score models or the naive baseline on a patch test set or labelled images",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--model", type=Path, action="append", default=[], help="model bundle (repeat to ensemble)"
    )
    data = parser.add_mutually_exclusive_group(required=True)
    data.add_argument("--patches", type=Path, help="patch test set: DIR/<Class>/*.png")
    data.add_argument("--images", type=Path, help="folder of whole images (needs --labels)")
    parser.add_argument("--labels", type=Path, help="cells CSV (image,row,col,label)")
    parser.add_argument(
        "--naive", action="store_true", help="score the naive baseline (folder label per cell)"
    )
    parser.add_argument(
        "--classes", type=_classes_arg, help="class list for --naive (default: from the data)"
    )
    parser.add_argument("--rows", type=int, help="grid rows for --images (default: the model's)")
    parser.add_argument("--cols", type=int, help="grid columns for --images (default: the model's)")
    parser.add_argument("--patch-size", type=int, help="override the models' input size in px")
    parser.add_argument("--device", help="cpu, cuda or cuda:N (default: CUDA if present)")
    parser.add_argument("--precision", choices=PRECISIONS, default="auto")
    parser.add_argument("--out", type=Path, help="write the JSON report here")
    parser.set_defaults(func=run)


def _check_args(args: argparse.Namespace) -> None:
    if args.patches is not None:
        if args.labels is not None or args.naive:
            raise SeagrassError("--labels and --naive go with --images, not --patches")
        if args.rows is not None or args.cols is not None:
            raise SeagrassError("--rows/--cols do not apply to --patches (each patch is 1 x 1)")
    elif args.labels is None:
        raise SeagrassError("--images needs --labels cells.csv with the true cell labels")
    if args.naive:
        if args.model:
            raise SeagrassError("--naive scores the baseline without a model; drop --model")
    elif not args.model:
        raise SeagrassError("give at least one --model (or --naive for the baseline)")
    elif args.classes is not None:
        raise SeagrassError("--classes is for --naive; models bring their own class list")


def _models_info(paths: Sequence[Path], bundles: Sequence[ModelBundle]) -> list[dict[str, Any]]:
    return [
        {
            "path": str(path),
            "sha256": file_sha256(path),
            "kind": bundle.meta.kind,
            "inference_path": bundle.meta.inference_path,
            "patch_size": bundle.meta.patch_size,
        }
        for path, bundle in zip(paths, bundles, strict=True)
    ]


def run(args: argparse.Namespace) -> int:
    _check_args(args)
    output: dict[str, Any] = {}
    if args.naive:
        evaluation = score_naive(args.images, args.labels, args.classes)
        output.update(data=str(args.images), labels=str(args.labels), models=[])
        title = f"naive baseline on {args.images}"
    else:
        bundles = [load_bundle(path) for path in args.model]
        patches = args.patches is not None
        predictor = Predictor(
            bundles,
            device=args.device,
            rows=1 if patches else args.rows,
            cols=1 if patches else args.cols,
            patch_size=... if args.patch_size is None else args.patch_size,
            precision=args.precision,
        )
        models = _models_info(args.model, bundles)
        if patches:
            evaluation = score_patch_set(predictor, args.patches)
            output.update(data=str(args.patches), models=models)
            title = f"patch test set {args.patches}"
        else:
            evaluation = score_images(predictor, args.images, args.labels)
            output.update(data=str(args.images), labels=str(args.labels), models=models)
            output["grid"] = [predictor.rows, predictor.cols]
            title = f"images in {args.images} on a {predictor.rows} x {predictor.cols} grid"
    for reason in evaluation.skipped:
        print(f"skipped: {reason}", file=sys.stderr)
    if evaluation.y_true.size == 0:
        raise SeagrassError("nothing to score: every image failed to load")
    output.update(evaluation.to_dict())
    report = evaluation.report()
    unit = "patches" if evaluation.mode == "patches" else "cells"
    print(f"{title}: {evaluation.y_true.size} {unit} from {evaluation.images} image(s)")
    print(report.format_table())
    if evaluation.cover_error is not None:
        errors = ", ".join(f"{k} {v:.2f}" for k, v in evaluation.cover_error.items())
        print(f"mean absolute cover error (percentage points): {errors}")
    if args.out is not None:
        _write_json(args.out, output)
        print(f"wrote {args.out}")
    return 1 if evaluation.skipped else 0
