"""The README's notebook example runs as written (with this checkout's interpreter)."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest

from tests.ml.readme_example import readme_example, run_example

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


def test_readme_notebook_example_trains_predicts_and_scores(tmp_path: Path) -> None:
    code = readme_example()
    assert "import ml" in code and "ml.train_seafeats" in code and "ml.score_images" in code
    out = run_example(sys.executable, tmp_path, timeout=280)
    name, labels = out.splitlines()[0].split(" ", 1)
    assert name.endswith(".png") and labels.startswith("[")
    scores = re.search(r"cell F1 ([0-9.]+), naive baseline ([0-9.]+)", out)
    assert scores is not None, out
    assert 0.0 <= float(scores.group(1)) <= 1.0 and 0.0 < float(scores.group(2)) <= 1.0
