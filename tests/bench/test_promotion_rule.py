"""The promotion-rule bench's summary counts what each rule left serving."""

from __future__ import annotations

import pytest

from bench.promotion_rule import parse_args, summarise


def test_summary_counts_better_and_worse_per_rule(capsys: pytest.CaptureFixture[str]) -> None:
    runs = [
        {"keep": 0.0, "fine-tune": 5.0, "corrections": 5.0, "cross-val": 0.0,
         "promoted:corrections": 1.0, "promoted:cross-val": 0.0},
        {"keep": 0.0, "fine-tune": -3.0, "corrections": 0.0, "cross-val": -3.0,
         "promoted:corrections": 0.0, "promoted:cross-val": 1.0},
        {"keep": 0.0, "fine-tune": 1.0, "corrections": 1.0, "cross-val": 1.0,
         "promoted:corrections": 1.0, "promoted:cross-val": 1.0},
    ]  # fmt: skip
    summarise(runs)
    lines = {line.split()[0]: line.split() for line in capsys.readouterr().out.splitlines()[2:]}
    assert lines["keep"][1:] == ["0/3", "0", "0", "+0.0", "+0.0"]
    assert lines["fine-tune"][1:] == ["3/3", "2", "1", "+1.0", "+1.0"]
    assert lines["corrections"][1:] == ["2/3", "2", "0", "+1.0", "+2.0"]
    assert lines["cross-val"][1:] == ["2/3", "1", "1", "+0.0", "-0.7"]
    assert parse_args(["--quick"]).images == 8
