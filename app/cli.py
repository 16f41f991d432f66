"""The ``seagrass`` console script: service commands plus the ml library's commands."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from ml.cli import COMMAND_MODULES as ML_COMMAND_MODULES
from ml.cli import register_modules, run_parsed


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    print(f"Seagrass service at http://{args.host}:{args.port}/", flush=True)
    uvicorn.run("app.main:create_app", factory=True, host=args.host, port=args.port)
    return 0


def _register_serve(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    serve = subparsers.add_parser("serve", help="run the web service")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.set_defaults(func=_serve)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="seagrass", description="Seagrass survey annotation, training and review service"
    )
    subparsers = parser.add_subparsers(title="commands", metavar="COMMAND")
    _register_serve(subparsers)
    register_modules(subparsers, ML_COMMAND_MODULES)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    return run_parsed(build_parser(), argv)
