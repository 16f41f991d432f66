"""Modules a newcomer can read: no source file of app/, ml/, worker/ or frontend/js over
600 lines, and no Python function over 150 (Biome holds the JavaScript functions to the
same limit in `make jslint`)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MAX_FILE_LINES = 600
MAX_FUNCTION_LINES = 150


def sources(suffix: str) -> list[Path]:
    folders = ["app", "ml", "worker"] if suffix == ".py" else ["frontend/js"]
    return sorted(p for folder in folders for p in (ROOT / folder).rglob(f"*{suffix}"))


def test_no_source_file_is_over_600_lines() -> None:
    long = {
        str(p.relative_to(ROOT)): n
        for p in sources(".py") + sources(".js")
        if (n := len(p.read_text(encoding="utf-8").splitlines())) > MAX_FILE_LINES
    }
    assert not long, f"split these by responsibility: {long}"


def test_no_python_function_is_over_150_lines() -> None:
    long = {}
    for path in sources(".py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                lines = (node.end_lineno or node.lineno) - node.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long[f"{path.relative_to(ROOT)}:{node.name}"] = lines
    assert not long, f"split these functions: {long}"
