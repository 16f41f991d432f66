"""``export-onnx``: a model bundle as an ONNX file that onnxruntime runs without torch."""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "export-onnx",
        help="write a model bundle as ONNX (grid, input size, classes in its metadata)",
        description=(
            "Export a SeaFeats or SeaCLIP bundle to ONNX. The graph takes uint8 RGB pixels "
            "(N, H, W, 3) and returns per-cell logits and probabilities; docs/onnx.md shows "
            "the onnxruntime script that prepares a photo and reads the grid back."
        ),
    )
    parser.add_argument("--model", required=True, type=Path, help="model bundle (.pt)")
    parser.add_argument("--out", required=True, type=Path, help="ONNX file to write")
    parser.set_defaults(func=export_model)


def export_model(args: argparse.Namespace) -> int:
    # Imported here: ``--help`` loads no torch.
    from ml.onnx_export import export_bundle_file

    out = export_bundle_file(args.model, args.out)
    print(f"wrote {out} ({out.stat().st_size:,} bytes)")
    return 0
