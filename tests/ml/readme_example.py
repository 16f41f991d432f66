"""The README's notebook example, as the README holds it, and a way to run it."""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
SECTION = "## The library in a notebook"


def readme_example() -> str:
    """The first fenced ``python`` block of the README's notebook section, verbatim."""
    text = (REPO_ROOT / "README.md").read_text(encoding="utf-8")
    section = text[text.index(SECTION) :]
    found = re.search(r"```python\n(.*?)```", section, re.S)
    assert found is not None, f"no python block under {SECTION!r} in README.md"
    return found.group(1)


def run_example(python: str | Path, workdir: Path, timeout: float) -> str:
    """Run the example with ``python`` in ``workdir`` (the inference plans cached there,
    one torch thread); its standard output."""
    script = workdir / "readme_example.py"
    script.write_text(readme_example(), encoding="utf-8")
    env = {
        **os.environ,
        "XDG_CACHE_HOME": str(workdir / "cache"),
        "OMP_NUM_THREADS": "1",
        "PYTHONDONTWRITEBYTECODE": "1",
    }
    env.pop("PYTHONPATH", None)
    done = subprocess.run(
        [str(python), str(script)],
        cwd=workdir,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout
