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
The scoring itself lives in ml.evaluate.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ml.errors import SeagrassError
from ml.options import PRECISIONS

if TYPE_CHECKING:
    from ml.bundle import ModelBundle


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
    from ml.bundle import file_sha256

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
    # Heavy imports (torch) wait until the command runs, so `seagrass --help` is quick.
    from ml.bundle import load_bundle
    from ml.evaluate import score_images, score_naive, score_patch_set
    from ml.predictor import Predictor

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
