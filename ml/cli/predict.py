"""``init-model`` (an untrained bundle) and ``predict`` (JSON lines and overlays)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from ml.errors import GridError, ImageError, SeagrassError
from ml.imageio import IMAGE_SUFFIXES, ImageSource, LoadedImage, find_images
from ml.kinds import BUNDLE_KINDS
from ml.options import INFERENCE_PATHS, PRECISIONS

# Compiling costs tens of seconds per model on a small CPU and saves a fraction of a
# second per image, so ``--compile auto`` only compiles for runs at least this long.
COMPILE_MIN_IMAGES = 40
PROGRESS_MIN_IMAGES = 5


def _patch_size(text: str) -> int | None:
    if text.lower() in ("native", "none", "0"):
        return None
    try:
        value = int(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"not a whole number or 'native': {text!r}") from exc
    if value < 32:
        raise argparse.ArgumentTypeError(f"patch size must be at least 32 px, got {value}")
    return value


def _class_list(text: str) -> list[str]:
    names = [name.strip() for name in text.split(",") if name.strip()]
    if len(names) < 2:
        raise argparse.ArgumentTypeError("give at least two comma-separated class names")
    return names


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    init = subparsers.add_parser(
        "init-model",
        help="write an untrained (randomly initialised) model bundle",
        description="Write an untrained model bundle, so the pipeline runs before training.",
    )
    init.add_argument("--kind", required=True, choices=BUNDLE_KINDS)
    init.add_argument("--classes", required=True, type=_class_list, help="e.g. Background,Ferny")
    init.add_argument("--out", required=True, type=Path)
    init.add_argument("--rows", type=int, default=5)
    init.add_argument("--cols", type=int, default=8)
    init.add_argument(
        "--patch-size", type=_patch_size, default=224, help="px per cell, or 'native'"
    )
    init.add_argument(
        "--inference-path", choices=INFERENCE_PATHS, default=None, help="default: by kind"
    )
    init.add_argument("--seed", type=int, default=0)
    init.set_defaults(func=init_model)

    predict = subparsers.add_parser(
        "predict",
        help="classify the patch grid of photos (JSON lines, optional overlays)",
        description="Ensemble one or more model bundles over photos; one JSON line per image.",
    )
    predict.add_argument("inputs", nargs="+", metavar="IMAGE_OR_DIR")
    predict.add_argument("--model", action="append", required=True, type=Path)
    predict.add_argument("--out", required=True, type=Path, help="JSON lines file")
    predict.add_argument("--overlay-dir", type=Path, default=None)
    predict.add_argument("--rows", type=int, default=None, help="default: the first model's")
    predict.add_argument("--cols", type=int, default=None, help="default: the first model's")
    predict.add_argument(
        "--patch-size", type=_patch_size, default=..., help="px per cell or 'native'"
    )
    predict.add_argument("--device", default=None, help="cpu, cuda, cuda:1 (default: auto)")
    predict.add_argument("--precision", choices=PRECISIONS, default="auto")
    predict.add_argument(
        "--compile",
        choices=("auto", "on", "off"),
        default="auto",
        help=f"torch.compile the models (auto: for {COMPILE_MIN_IMAGES}+ images)",
    )
    predict.set_defaults(func=predict_images)


def init_model(args: argparse.Namespace) -> int:
    import torch

    torch.manual_seed(args.seed)
    provenance: dict[str, Any] = {
        "trained": False,
        "init": "random",
        "seed": args.seed,
        "created_by": "seagrass init-model",
        "created_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "note": "untrained: predictions are meaningless until the model is trained",
    }
    from ml.bundle import new_bundle, save_bundle

    bundle = new_bundle(
        args.kind,
        args.classes,
        rows=args.rows,
        cols=args.cols,
        patch_size=args.patch_size,
        inference_path=args.inference_path,
        provenance=provenance,
    )
    digest = save_bundle(bundle, args.out)
    print(f"wrote untrained {args.kind} bundle {args.out} (sha256 {digest})")
    return 0


def _collect_inputs(inputs: list[str], report: Any) -> list[Path]:
    """Image paths from files and folders; a folder without images is an error."""
    paths: list[Path] = []
    for text in inputs:
        path = Path(text)
        if path.is_dir():
            found = find_images(path)
            if not found:
                suffixes = ", ".join(sorted(IMAGE_SUFFIXES))
                report(f"{path}: no images found (looked for {suffixes})")
            paths.extend(found)
        elif path.exists():
            paths.append(path)
        else:
            report(f"{path}: file not found")
    return paths


def _overlay_name(path: Path, used: set[str]) -> str:
    name, count = f"{path.stem}.png", 1
    while name in used:
        count += 1
        name = f"{path.stem}-{count}.png"
    used.add(name)
    return name


def predict_images(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from ml.bundle import load_bundle
    from ml.predictor import Predictor

    failures: list[str] = []

    def report(message: str) -> None:
        failures.append(message)
        tqdm.write(f"seagrass predict: error: {message}", file=sys.stderr)

    if args.rows is not None or args.cols is not None:
        # Fail before loading models or images: 0 rows is never going to work.
        for value in (args.rows, args.cols):
            if value is not None and value < 1:
                raise GridError(f"rows and cols must be at least 1, got {value}")
    bundles = [load_bundle(path) for path in args.model]
    paths = _collect_inputs(args.inputs, report)
    compile_models = args.compile == "on" or (
        args.compile == "auto" and len(paths) >= COMPILE_MIN_IMAGES
    )
    predictor = Predictor(
        bundles,
        device=args.device,
        rows=args.rows,
        cols=args.cols,
        patch_size=args.patch_size,
        precision=args.precision,
        compile=compile_models,
    )
    if args.overlay_dir is not None:
        args.overlay_dir.mkdir(parents=True, exist_ok=True)

    def on_error(source: ImageSource | LoadedImage, exc: SeagrassError) -> None:
        report(str(exc))

    written = 0
    used_names: set[str] = set()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{args.out.name}.", suffix=".tmp", dir=args.out.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            progress = tqdm(
                total=len(paths),
                unit="image",
                file=sys.stderr,
                disable=len(paths) < PROGRESS_MIN_IMAGES,
            )
            with progress:
                for result in predictor.predict_many(_advance(paths, progress), on_error=on_error):
                    handle.write(json.dumps(result.prediction.to_json()) + "\n")
                    written += 1
                    if args.overlay_dir is not None:
                        _write_overlay(result, args.overlay_dir, used_names)
            handle.flush()
            os.fsync(handle.fileno())
        if written:
            os.replace(tmp_name, args.out)
    finally:
        Path(tmp_name).unlink(missing_ok=True)
    summary = f"wrote {written} prediction(s) to {args.out}" if written else "no predictions"
    if failures:
        print(f"{summary}; {len(failures)} input(s) failed", file=sys.stderr)
        return 1
    print(summary, file=sys.stderr)
    return 0


def _advance(paths: list[Path], progress: Any) -> Any:
    for path in paths:
        yield path
        progress.update(1)


def _write_overlay(result: Any, directory: Path, used: set[str]) -> None:
    from ml.overlay import render_overlay

    name = _overlay_name(Path(result.name), used)
    target = directory / name
    try:
        image = render_overlay(result.loaded.image, result.prediction)
        tmp = target.with_name(f".{target.name}.tmp")
        image.save(tmp, format="PNG")
        os.replace(tmp, target)
    except OSError as exc:
        raise ImageError(f"cannot write overlay {target}: {exc}") from exc
