"""What every ``train`` subcommand shares: grid, run and backbone options, checks of
the data folder and positive numbers, the progress bar and the closing report."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ml.errors import SeagrassError
from ml.options import BACKBONE_NAMES, DEFAULT_BACKBONE

# Help that several commands give, written once.
DATA_HELP = "survey folder, ROOT/<Class>/*.jpg: one subfolder per class"
CLASSES_HELP = "class list, background first"
BUNDLE_OUT_HELP = "model bundle to write"
CELLS_OUT_HELP = "cells CSV to write (image,row,col,label,prob_<group>...)"
DEVICE_HELP = "cpu, cuda or cuda:N (default: auto)"


def add_dataset_command(
    subparsers: argparse._SubParsersAction[argparse.ArgumentParser],
    name: str,
    *,
    help: str,
    description: str,
    out_help: str,
) -> argparse.ArgumentParser:
    """A subcommand that reads a class-folder survey (``--data``) and writes ``--out``."""
    parser = subparsers.add_parser(name, help=help, description=description)
    parser.add_argument("--data", required=True, help=DATA_HELP)
    parser.add_argument("--out", required=True, help=out_help)
    return parser


def add_grid_arguments(parser: argparse.ArgumentParser, *, patch_size: int = 64) -> None:
    parser.add_argument("--rows", type=int, default=5, help="grid rows (default 5)")
    parser.add_argument("--cols", type=int, default=8, help="grid columns (default 8)")
    parser.add_argument(
        "--patch-size",
        type=int,
        default=patch_size,
        help=f"pixels each grid cell is resized to (default {patch_size}; small on CPU)",
    )


def add_backbone_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--backbone",
        choices=BACKBONE_NAMES,
        default=DEFAULT_BACKBONE,
        help=f"encoder network (default {DEFAULT_BACKBONE}; an --init bundle brings its own)",
    )


def add_run_arguments(
    parser: argparse.ArgumentParser, *, epochs: int, lr: float, batch_size: int
) -> None:
    parser.add_argument("--epochs", type=int, default=epochs, help=f"(default {epochs})")
    parser.add_argument("--lr", type=float, default=lr, help=f"learning rate (default {lr:g})")
    parser.add_argument(
        "--batch-size", type=int, default=batch_size, help=f"(default {batch_size})"
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--device", default=None, help=DEVICE_HELP)
    parser.add_argument(
        "--threads", type=int, default=None, help="CPU threads for torch (default: torch's)"
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue an interrupted run from its checkpoint (OUT.ckpt)",
    )


def require_data_dir(path: str | Path) -> Path:
    path = Path(path)
    if not path.exists():
        raise SeagrassError(f"data folder not found: {path}")
    if not path.is_dir():
        raise SeagrassError(f"data path is not a folder: {path}")
    return path


def require_positive(**values: int | float | None) -> None:
    for name, value in values.items():
        if value is not None and value <= 0:
            raise SeagrassError(f"--{name.replace('_', '-')} must be positive, got {value}")


def run_with_progress(desc: str, trainer: Callable[..., Any], **kwargs: Any) -> Any:
    """Call ``trainer(progress=..., **kwargs)`` with a tqdm bar on stderr."""
    # Imported here, like the trainers in each handler: ``--help`` loads no torch.
    from ml.training.progress import tqdm_progress

    with tqdm_progress(desc) as progress:
        return trainer(progress=progress, **kwargs)


def parse_class_list(text: str | None) -> list[str] | None:
    return [c.strip() for c in text.split(",")] if text else None


def parse_threshold(text: str) -> float | None:
    if text.strip().lower() in ("none", "off", ""):
        return None
    try:
        value = float(text)
    except ValueError:
        raise SeagrassError(f"--threshold must be a number or 'none', got {text!r}") from None
    if not -1.0 <= value <= 1.0:
        raise SeagrassError(f"--threshold is a cosine similarity in [-1, 1], got {value}")
    return value


def report_bundle(bundle: Any, out: str) -> None:
    provenance = bundle.meta.provenance if hasattr(bundle, "meta") else {}
    for warning in provenance.get("warnings", []):
        print(f"warning: {warning}")
    history = provenance.get("history") or []
    last = history[-1] if history else {}
    loss = last.get("loss")
    summary = f"saved {out}"
    if isinstance(loss, float):
        summary += f" (final loss {loss:.4f})"
    print(summary)


def add_classifier_arguments(
    parser: argparse.ArgumentParser, *, init: str, epochs: int, lr: float, batch_size: int
) -> None:
    """The options SeaFeats and SeaCLIP share (their ``ClassifierConfig`` fields and what
    each run reads: reviewed cells, a bundle to fine-tune, a validation set)."""
    parser.add_argument(
        "--init",
        default=init,
        help=f"imagenet (the backbone's packaged ImageNet weights; default {init}), random, "
        "an ImageNet state dict file, an encoder file from `train simclr`, or a model bundle",
    )
    add_backbone_argument(parser)
    add_run_arguments(parser, epochs=epochs, lr=lr, batch_size=batch_size)
    parser.add_argument("--class-weights", default=None, help="e.g. 1.0,1.5,1.2,1.2")
    parser.add_argument("--classes", default=None, help=CLASSES_HELP)
    parser.add_argument("--cell-labels", default=None, help="reviewed cells CSV (overrides)")
    parser.add_argument(
        "--resume-from", default=None, help="fine-tune a trained bundle (strong augmentation)"
    )
    parser.add_argument("--val-images", default=None, help="validation images folder")
    parser.add_argument("--val-labels", default=None, help="validation cells CSV")


def classifier_fields(args: argparse.Namespace) -> dict[str, Any]:
    """The ``ClassifierConfig`` fields the shared options give."""
    if (args.val_images is None) != (args.val_labels is None):
        raise SeagrassError("--val-images and --val-labels go together")
    return {
        "init": args.init,
        "resume_from": args.resume_from,
        "backbone": args.backbone,
        "epochs": args.epochs,
        "lr": args.lr,
        "batch_size": args.batch_size,
        "patch_size": args.patch_size,
        "rows": args.rows,
        "cols": args.cols,
        "classes": parse_class_list(args.classes),
        "class_weights": args.class_weights,
        "seed": args.seed,
    }


def train_classifier(
    desc: str, trainer: Callable[..., Any], args: argparse.Namespace, **inputs: Any
) -> int:
    """Run a classifier trainer on the shared options' data and report the bundle."""
    bundle = run_with_progress(
        desc,
        trainer,
        data_dir=args.data,
        out=args.out,
        cell_labels=args.cell_labels,
        resume=args.resume,
        validation=(args.val_images, args.val_labels) if args.val_images is not None else None,
        device=args.device,
        num_threads=args.threads,
        **inputs,
    )
    report_bundle(bundle, args.out)
    return 0
