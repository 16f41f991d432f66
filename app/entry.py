"""The ``seagrass`` console script's entry point, kept apart from ``app.cli``.

multiprocessing starts a child process by re-running the parent's main script, and the
script of ``seagrass serve`` would import the whole CLI, torch included (about 900 MB
and seconds per child), in every image work process (``app.workpool``). Importing the
CLI only when the script's ``main`` runs keeps those children small.
"""

from __future__ import annotations


def main() -> int:
    from app.cli import main as run_cli

    return run_cli()
