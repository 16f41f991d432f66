"""Command-line entry points of the ml library, one module per command group.

Each module listed in ``COMMAND_MODULES`` exposes ``register(subparsers)``, which adds
its subcommands with ``set_defaults(func=handler)``; a handler takes the parsed
arguments and returns the exit status. The service's ``seagrass`` CLI mounts these
next to its own commands; ``python -m ml`` runs them alone.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence

from ml.errors import SeagrassError

COMMAND_MODULES: tuple[str, ...] = (
    "ml.cli.predict",
    "ml.cli.evaluate",
    "ml.cli.synthetic",
    "ml.cli.train",
    "ml.cli.pseudo_label",
    "ml.cli.export_onnx",
)

Registrar = Callable[["argparse._SubParsersAction[argparse.ArgumentParser]"], None]


def register_modules(
    subparsers: argparse._SubParsersAction[argparse.ArgumentParser], modules: Sequence[str]
) -> None:
    for name in modules:
        importlib.import_module(name).register(subparsers)


def run_parsed(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> int:
    """Parse, dispatch, and turn user-facing errors into one line and a non-zero exit."""
    args = parser.parse_args(argv)
    handler = getattr(args, "func", None)
    if handler is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(handler(args) or 0)
    except SeagrassError as exc:
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130


def build_parser(prog: str = "seagrass-ml") -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__)
    subparsers = parser.add_subparsers(title="commands", metavar="COMMAND")
    register_modules(subparsers, COMMAND_MODULES)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    return run_parsed(build_parser(), argv)
