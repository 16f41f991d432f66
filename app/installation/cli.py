"""``seagrass weights list|fetch|import``: model weights for offline and air-gapped labs.

The service and workers find installed weights under ``<data_dir>/weights`` by
themselves; no environment variable has to point at them.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from app.config import get_settings
from app.installation import service
from app.installation.catalog import CATALOG, WeightKind, spec_for
from app.installation.weights import fetch, install_file, installed, progress_printer

KINDS = [kind.value for kind in WeightKind]


def _list(args: argparse.Namespace) -> int:
    settings = get_settings()
    print(f"Weights folder: {settings.weights_dir.resolve()}")
    statuses = {
        WeightKind.clip: service.clip_weights(settings),
        WeightKind.resnet18: service.imagenet_resnet18(settings),
    }
    for kind, status in statuses.items():
        entry = installed(settings.weights_dir, kind)
        if entry is not None:
            print(
                f"  {kind.value:9} installed: {entry.title}, {entry.size:,} bytes, "
                f"sha256 {entry.sha256[:16]}..., {entry.source}, {entry.installed_at}"
            )
        elif status.available:
            print(f"  {kind.value:9} available from the settings: {status.name}")
        else:
            print(f"  {kind.value:9} missing: {status.reason}")
            print(f"  {'':9} {status.how_to_add}")
    return 0


def _fetch(args: argparse.Namespace) -> int:
    settings = get_settings()
    kinds = [WeightKind(args.kind)] if args.kind else list(WeightKind)
    for kind in kinds:
        spec = spec_for(kind, settings.weights_mirror)
        print(f"Fetching {spec.title} from {spec.url}", flush=True)
        update, close = progress_printer(spec.filename)
        try:
            entry = fetch(settings.weights_dir, spec, update)
        finally:
            close()
        print(f"Installed {entry.title} ({entry.size:,} bytes, sha256 {entry.sha256})")
    return 0


def _import(args: argparse.Namespace) -> int:
    settings = get_settings()
    kind = WeightKind(args.kind)
    spec = CATALOG[kind]
    config = Path(args.model_config) if args.model_config else None
    clip_model = args.model or spec.clip_model
    title = spec.title if config is None and args.model is None else f"CLIP {clip_model}"
    if config is not None:
        title = f"CLIP {config.stem}"
    source = Path(args.file)
    print(f"Checking {source} by loading it as {kind.value} weights...", flush=True)
    entry = install_file(
        settings.weights_dir,
        kind,
        source,
        title=title,
        origin=f"imported from {source.resolve()}",
        clip_model=clip_model if kind is WeightKind.clip else "",
        clip_model_config=config,
    )
    print(f"Installed {entry.title} ({entry.size:,} bytes, sha256 {entry.sha256})")
    return 0


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "weights",
        help="list, download or import model weights (CLIP, ImageNet ResNet-18)",
        description=(
            "Model weights the service can use: CLIP ViT-B/32 (OpenAI) makes SeaCLIP's "
            "training labels; torchvision's ImageNet ResNet-18 can initialise encoders. "
            "They are kept under the data folder, where the service and workers find them."
        ),
    )
    commands = parser.add_subparsers(title="commands", metavar="COMMAND", required=True)
    listing = commands.add_parser("list", help="show what is installed and what is missing")
    listing.set_defaults(func=_list)
    fetching = commands.add_parser(
        "fetch",
        help="download weights (needs internet; resumes an interrupted download)",
        description="Download, verify the checksum, check by loading, and install.",
    )
    fetching.add_argument("--kind", choices=KINDS, help="only this kind (default: all)")
    fetching.set_defaults(func=_fetch)
    importing = commands.add_parser(
        "import",
        help="install a weights file carried in by hand (checked by loading it)",
    )
    importing.add_argument("file", help="the weights file, e.g. ViT-B-32.pt or resnet18-*.pth")
    importing.add_argument("--kind", choices=KINDS, default=WeightKind.clip.value)
    importing.add_argument(
        "--model",
        default=None,
        help=f"CLIP: the open_clip architecture (default {CATALOG[WeightKind.clip].clip_model})",
    )
    importing.add_argument(
        "--model-config",
        default=None,
        help="CLIP: an open_clip model config .json for an architecture open_clip lacks",
    )
    importing.set_defaults(func=_import)
