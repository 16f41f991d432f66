"""``train`` commands: ``train simclr``, ``train seafeats`` and ``train seaclip``
(``ml.cli.train_seaclip``). Each builds its trainer's config dataclass from the
options; the options every trainer shares come from ``ml.cli.common``.
"""

from __future__ import annotations

import argparse

from ml.cli.common import (
    BUNDLE_OUT_HELP,
    add_backbone_argument,
    add_classifier_arguments,
    add_dataset_command,
    add_grid_arguments,
    add_run_arguments,
    classifier_fields,
    parse_threshold,
    require_data_dir,
    require_positive,
    run_with_progress,
    train_classifier,
)
from ml.cli.train_seaclip import register_seaclip
from ml.options import (
    LABEL_FEATURES,
    SEAFEATS_BATCH_SIZE,
    SEAFEATS_EPOCHS,
    SEAFEATS_INIT,
    SEAFEATS_LABEL_FEATURES,
    SEAFEATS_LR,
    SEAFEATS_PATCH_SIZE,
    SEAFEATS_REFINE_ROUNDS,
)


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    train = subparsers.add_parser("train", help="train models (SimCLR, SeaFeats, SeaCLIP)")
    train_subparsers = train.add_subparsers(title="trainers", metavar="TRAINER")
    train.set_defaults(func=lambda args: _print_help(train))
    _register_simclr(train_subparsers)
    _register_seafeats(train_subparsers)
    register_seaclip(train_subparsers)


def _print_help(parser: argparse.ArgumentParser) -> int:
    parser.print_help()
    return 2


# ------------------------------------------------------------------ simclr


def _register_simclr(train_subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = train_subparsers.add_parser(
        "simclr",
        help="SimCLR pretext on unlabeled patches (encoder init for SeaFeats)",
        description="Contrastive pretraining of an encoder on every grid patch of every "
        "image under --data (any layout); writes an encoder file. It pays for a random-init "
        "backbone; with --init imagenet SeaFeats needs none.",
    )
    parser.add_argument("--data", required=True, help="folder of images (any layout)")
    parser.add_argument("--out", required=True, help="encoder file to write")
    add_backbone_argument(parser)
    add_grid_arguments(parser, patch_size=64)
    add_run_arguments(parser, epochs=20, lr=1e-3, batch_size=64)
    parser.add_argument("--crop-size", type=int, default=None, help="view size (default: patch)")
    parser.add_argument(
        "--colour-jitter",
        type=float,
        default=0.4,
        help="colour jitter strength of the views, 0 (off) to 1 (default 0.4)",
    )
    parser.add_argument("--temperature", type=float, default=0.07, help="NT-Xent temperature")
    parser.set_defaults(func=_run_simclr)


def _run_simclr(args: argparse.Namespace) -> int:
    from ml.training.config import SimCLRConfig
    from ml.training.simclr import train_simclr

    require_data_dir(args.data)
    require_positive(
        epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, temperature=args.temperature
    )
    config = SimCLRConfig(
        backbone=args.backbone,
        epochs=args.epochs,
        batch_size=args.batch_size,
        crop_size=args.crop_size,
        colour_jitter=args.colour_jitter,
        patch_size=args.patch_size,
        rows=args.rows,
        cols=args.cols,
        lr=args.lr,
        temperature=args.temperature,
        seed=args.seed,
    )
    run_with_progress(
        "simclr",
        train_simclr,
        data_dir=args.data,
        out=args.out,
        config=config,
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
    parser = add_dataset_command(
        train_subparsers,
        "seafeats",
        help="SeaFeats: patch classifier from image-level labels (feature-similarity loss)",
        description="Class folders under --data are the image-level labels; the first "
        "class is background (Background first, then the rest in sorted order).",
        out_help=BUNDLE_OUT_HELP,
    )
    add_classifier_arguments(
        parser,
        init=SEAFEATS_INIT,
        epochs=SEAFEATS_EPOCHS,
        lr=SEAFEATS_LR,
        batch_size=SEAFEATS_BATCH_SIZE,
    )
    add_grid_arguments(parser, patch_size=SEAFEATS_PATCH_SIZE)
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
        choices=LABEL_FEATURES,
        default=SEAFEATS_LABEL_FEATURES,
        help="how cells are encoded for templates and pseudo-labels: patch (each cell "
        "alone; default, measured better at small cells) or whole (pooled from the "
        "whole-image pass, as the paper)",
    )
    parser.add_argument(
        "--refine-rounds",
        type=int,
        default=SEAFEATS_REFINE_ROUNDS,
        help="rebuild the class templates from the cells each label claims, at most this "
        "many times per epoch (stops once no cell changes); 0 keeps the paper's "
        f"image-level templates; default {SEAFEATS_REFINE_ROUNDS}",
    )
    parser.add_argument(
        "--freeze-encoder",
        action="store_true",
        help="train the head alone (the encoder keeps its weights): a quick fine-tune of "
        "a trained bundle given as --init",
    )
    parser.set_defaults(func=_run_seafeats)


def _run_seafeats(args: argparse.Namespace) -> int:
    from ml.training.config import SeaFeatsConfig
    from ml.training.seafeats import train_seafeats

    require_data_dir(args.data)
    require_positive(
        epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, encoder_lr=args.encoder_lr
    )
    config = SeaFeatsConfig(
        **classifier_fields(args),
        encoder_lr=args.encoder_lr,
        label_features=args.label_features,
        refine_rounds=args.refine_rounds,
        freeze_encoder=args.freeze_encoder,
        threshold=parse_threshold(args.threshold),
    )
    return train_classifier("seafeats", train_seafeats, args, config=config)
