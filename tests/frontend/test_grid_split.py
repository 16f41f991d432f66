"""The review grid in the browser splits an image exactly as the server does: the web
UI's ``splitBounds`` (frontend/js/grid-geometry.js, run by Node) against
``ml.grid.split_bounds`` and numpy's ``array_split`` over a sweep of sizes."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from ml.grid import split_bounds

REPO_ROOT = Path(__file__).resolve().parents[2]
GEOMETRY = REPO_ROOT / "frontend" / "js" / "grid-geometry.js"
LENGTHS = (*range(1, 40), 470, 904, 2600, 3001, 4000, 4624)
CASES = [(length, parts) for length in LENGTHS for parts in range(1, 13) if parts <= length]


def js_split_bounds(cases: list[tuple[int, int]]) -> list[list[list[int]]]:
    node = shutil.which("node")
    if node is None:
        message = "node is not installed; the web UI's grid split is NOT being checked"
        if os.environ.get("CI") == "true":
            pytest.fail(message)
        pytest.skip(message)
    script = (
        f"import {{ splitBounds }} from {json.dumps(GEOMETRY.as_uri())};"
        f"console.log(JSON.stringify({json.dumps(cases)}.map(([l, p]) => splitBounds(l, p))));"
    )
    command = [node, "--input-type=module", "-e", script]
    run = subprocess.run(command, capture_output=True, text=True, timeout=60, check=True)
    result: list[list[list[int]]] = json.loads(run.stdout)
    return result


def test_browser_grid_splits_like_the_server_and_numpy() -> None:
    got = js_split_bounds(CASES)
    for (length, parts), bounds in zip(CASES, got, strict=True):
        expected = [(int(c[0]), int(c[-1]) + 1) for c in np.array_split(np.arange(length), parts)]
        js = [tuple(b) for b in bounds]
        assert js == split_bounds(length, parts) == expected, (length, parts)
