"""``train`` commands: ``train simclr``, ``train seafeats`` and (hooked in) ``train seaclip``.

Other trainers join through ``TRAINER_REGISTRARS``: each entry names
``module:function``, a function taking the ``train`` subparsers and adding its own
subcommand (SeaCLIP: ``ml.training.seaclip_cli:register_seaclip``). A registrar whose
module does not exist yet is skipped. Registrars can reuse the helpers below
(``add_grid_arguments``, ``add_run_arguments``, ``run_with_progress``,
``require_data_dir``) so every trainer takes its options the same way.
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ml.errors import SeagrassError
from ml.options import (
    SEAFEATS_BATCH_SIZE,
    SEAFEATS_EPOCHS,
    SEAFEATS_INIT,
    SEAFEATS_LABEL_FEATURES,
    SEAFEATS_LR,
    SEAFEATS_PATCH_SIZE,
)

TRAINER_REGISTRARS: tuple[str, ...] = ("ml.training.seaclip_cli:register_seaclip",)


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    train = subparsers.add_parser("train", help="train models (SimCLR, SeaFeats, SeaCLIP)")
    train_subparsers = train.add_subparsers(title="trainers", metavar="TRAINER")
    train.set_defaults(func=lambda args: _print_help(train))
    _register_simclr(train_subparsers)
    _register_seafeats(train_subparsers)
    for entry in TRAINER_REGISTRARS:
        module_name, _, function = entry.partition(":")
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                continue  # that trainer is not part of this installation
            raise
        getattr(module, function)(train_subparsers)


def _print_help(parser: argparse.ArgumentParser) -> int:
    parser.print_help()
    return 2


# ------------------------------------------------------------------ shared helpers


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
    from ml.models import BACKBONES, DEFAULT_BACKBONE

    parser.add_argument(
        "--backbone",
        choices=sorted(BACKBONES),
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
    parser.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: auto)")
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
    from ml.training.common import tqdm_progress

    with tqdm_progress(desc) as progress:
        return trainer(progress=progress, **kwargs)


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


def _report(bundle: Any, out: str) -> None:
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


# ------------------------------------------------------------------ simclr


def _register_simclr(train_subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = train_subparsers.add_parser(
        "simclr",
        help="SimCLR pretext on unlabeled patches (encoder init for SeaFeats)",
        description="Contrastive pretraining of the ResNet-18 encoder on every grid patch "
        "of every image under --data (any layout); writes an encoder file.",
    )
    parser.add_argument("--data", required=True, help="folder of images (any layout)")
    parser.add_argument("--out", required=True, help="encoder file to write")
    add_backbone_argument(parser)
    add_grid_arguments(parser, patch_size=64)
    add_run_arguments(parser, epochs=20, lr=1e-3, batch_size=64)
    parser.add_argument("--crop-size", type=int, default=None, help="view size (default: patch)")
    parser.add_argument("--temperature", type=float, default=0.07, help="NT-Xent temperature")
    parser.set_defaults(func=_run_simclr)


def _run_simclr(args: argparse.Namespace) -> int:
    from ml.training.simclr import train_simclr

    require_data_dir(args.data)
    require_positive(
        epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, temperature=args.temperature
    )
    run_with_progress(
        "simclr",
        train_simclr,
        data_dir=args.data,
        out=args.out,
        epochs=args.epochs,
        batch_size=args.batch_size,
        crop_size=args.crop_size,
        patch_size=args.patch_size,
        rows=args.rows,
        cols=args.cols,
        lr=args.lr,
        temperature=args.temperature,
        backbone=args.backbone,
        seed=args.seed,
        device=args.device,
        num_threads=args.threads,
        resume=args.resume,
    )
    print(f"saved encoder {args.out}")
    return 0


# ------------------------------------------------------------------ seafeats


def _register_seafeats(
    train_subparsers: argparse._SubParsersAction[argparse.ArgumentParser],
) -> None:
    parser = train_subparsers.add_parser(
        "seafeats",
        help="SeaFeats: patch classifier from image-level labels (feature-similarity loss)",
        description="Class folders under --data are the image-level labels; the first "
        "class is background (Background first, then the rest in sorted order).",
    )
    parser.add_argument("--data", required=True, help="folder with one subfolder per class")
    parser.add_argument("--out", required=True, help="model bundle to write")
    parser.add_argument(
        "--init",
        default=SEAFEATS_INIT,
        help="random (default), imagenet (the backbone's packaged ImageNet weights), an "
        "ImageNet state dict file, an encoder file from `train simclr`, or a model bundle",
    )
    add_backbone_argument(parser)
    add_grid_arguments(parser, patch_size=SEAFEATS_PATCH_SIZE)
    add_run_arguments(
        parser, epochs=SEAFEATS_EPOCHS, lr=SEAFEATS_LR, batch_size=SEAFEATS_BATCH_SIZE
    )
    parser.add_argument(
        "--threshold",
        default="none",
        help="also mark a cell background when its cosine to the background template "
        "exceeds this (the reference code's 0.6; needs a pretrained encoder); default none",
    )
    parser.add_argument(
        "--encoder-lr",
        type=float,
        default=None,
        help="encoder learning rate (default min(lr, 1e-4): a fast encoder drifts until "
        "every cell looks like its image's class)",
    )
    parser.add_argument(
        "--label-features",
        choices=("whole", "patch"),
        default=SEAFEATS_LABEL_FEATURES,
        help="how cells are encoded for templates and pseudo-labels: patch (each cell "
        "alone; default, measured better at small cells) or whole (pooled from the "
        "whole-image pass, as the paper)",
    )
    parser.add_argument("--class-weights", default=None, help="e.g. 1.0,1.5,1.2,1.2")
    parser.add_argument("--classes", default=None, help="class list, background first")
    parser.add_argument("--cell-labels", default=None, help="reviewed cells CSV (overrides)")
    parser.add_argument(
        "--resume-from", default=None, help="fine-tune a trained bundle (strong augmentation)"
    )
    parser.add_argument("--val-images", default=None, help="validation images folder")
    parser.add_argument("--val-labels", default=None, help="validation cells CSV")
    parser.set_defaults(func=_run_seafeats)


def _run_seafeats(args: argparse.Namespace) -> int:
    from ml.training.seafeats import train_seafeats

    require_data_dir(args.data)
    require_positive(
        epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, encoder_lr=args.encoder_lr
    )
    if (args.val_images is None) != (args.val_labels is None):
        raise SeagrassError("--val-images and --val-labels go together")
    classes = [c.strip() for c in args.classes.split(",")] if args.classes else None
    bundle = run_with_progress(
        "seafeats",
        train_seafeats,
        data_dir=args.data,
        out=args.out,
        init=args.init,
        backbone=args.backbone,
        epochs=args.epochs,
        lr=args.lr,
        encoder_lr=args.encoder_lr,
        label_features=args.label_features,
        batch_size=args.batch_size,
        patch_size=args.patch_size,
        rows=args.rows,
        cols=args.cols,
        threshold=parse_threshold(args.threshold),
        class_weights=args.class_weights,
        classes=classes,
        cell_labels=args.cell_labels,
        resume_from=args.resume_from,
        resume=args.resume,
        val_images=args.val_images,
        val_labels=args.val_labels,
        seed=args.seed,
        device=args.device,
        num_threads=args.threads,
    )
    _report(bundle, args.out)
    return 0
