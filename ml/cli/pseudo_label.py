"""``pseudo-label``: zero-shot CLIP labels for every grid cell (SeaCLIP's training labels)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ml.cli.common import CELLS_OUT_HELP, CLASSES_HELP, DEVICE_HELP, add_dataset_command
from ml.errors import SeagrassError
from ml.grid import validate_grid


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = add_dataset_command(
        subparsers,
        "pseudo-label",
        help="zero-shot CLIP labels for every grid cell (training labels for SeaCLIP)",
        description="CLIP labels every cell under --data with prompt ensembles: a cell whose "
        "top prompt is a seagrass prompt takes its image's class, any other Background.",
        out_help=CELLS_OUT_HELP,
    )
    add_clip_arguments(parser)
    parser.add_argument(
        "--prompts",
        default=None,
        help="prompt set: a YAML file or a preset (deepseagrass, the default; "
        "global-wetlands, with the Fish outlier group)",
    )
    parser.add_argument("--classes", default=None, help=CLASSES_HELP)
    parser.add_argument(
        "--no-image-labels",
        action="store_true",
        help="ignore class folders (any layout): seagrass cells take the class named like "
        "their prompt group (needs --classes, e.g. Background,Seagrass,Fish)",
    )
    parser.add_argument("--rows", type=int, default=5, help="grid rows (default 5)")
    parser.add_argument("--cols", type=int, default=8, help="grid columns (default 8)")
    parser.add_argument("--batch-size", type=int, default=64, help="cells per CLIP batch")
    parser.add_argument("--device", default=None, help=DEVICE_HELP)
    parser.add_argument("--threads", type=int, default=None, help="CPU threads for torch")
    parser.set_defaults(func=run)


def add_clip_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--clip-model",
        default="ViT-B-32",
        help="open_clip architecture, or a model config .json (default ViT-B-32)",
    )
    parser.add_argument(
        "--clip-pretrained",
        default="openai",
        help="open_clip weights tag or local checkpoint file (default openai; needs "
        "internet or a cached copy). OpenAI's weights as a file need QuickGELU: use "
        "--clip-model ViT-B-32-quickgelu or --clip-quick-gelu",
    )
    parser.add_argument(
        "--clip-cache-dir", default=None, help="where downloaded CLIP weights are cached"
    )
    parser.add_argument(
        "--clip-quick-gelu",
        action="store_true",
        help="force QuickGELU (OpenAI weights given as a file to plain ViT-B-32)",
    )


def run(args: argparse.Namespace) -> int:
    from ml.clip.loader import load_clip
    from ml.clip.prompts import resolve_prompts
    from ml.clip.pseudo_label import (
        check_prompts_fit,
        pseudo_label,
        summarise,
        write_pseudo_labels,
    )
    from ml.datasets import scan_labelled_folder
    from ml.training.progress import tqdm_progress
    from ml.training.runtime import resolve_device, torch_threads

    data = Path(args.data)
    if not data.is_dir():
        raise SeagrassError(
            f"data folder not found: {data}" if not data.exists() else f"not a folder: {data}"
        )
    validate_grid(args.rows, args.cols)
    if args.batch_size < 1:
        raise SeagrassError(f"--batch-size must be at least 1, got {args.batch_size}")
    if args.threads is not None and args.threads < 1:
        raise SeagrassError(f"--threads must be at least 1, got {args.threads}")
    out = Path(args.out)
    if out.is_dir():
        raise SeagrassError(f"--out is a folder, expected a CSV file path: {out}")
    classes = [c.strip() for c in args.classes.split(",")] if args.classes else None
    image_labels = not args.no_image_labels
    if not image_labels and classes is None:
        raise SeagrassError("--no-image-labels needs --classes (background first)")
    if image_labels:
        classes = scan_labelled_folder(data, classes)[0]
    prompts = resolve_prompts(args.prompts, classes)
    check_prompts_fit(prompts, classes or [], image_labels)
    device = resolve_device(args.device)
    with torch_threads(args.threads):
        clip = load_clip(
            args.clip_model,
            args.clip_pretrained,
            device=device,
            cache_dir=args.clip_cache_dir,
            quick_gelu=args.clip_quick_gelu,
        )
        with tqdm_progress("pseudo-label") as progress:
            labels = pseudo_label(
                data,
                clip=clip,
                prompts=prompts,
                rows=args.rows,
                cols=args.cols,
                classes=classes,
                batch_size=args.batch_size,
                image_labels=image_labels,
                progress=progress,
            )
    write_pseudo_labels(out, labels, prompts)
    counts = ", ".join(f"{label} {count}" for label, count in summarise(labels).items())
    images = len({cell.image for cell in labels})
    print(f"wrote {len(labels)} cells of {images} images to {out} ({counts})")
    sys.stdout.flush()
    return 0
