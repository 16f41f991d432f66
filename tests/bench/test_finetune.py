"""bench/finetune.py's summary: gains against each seed's own model, shares of the
10-epoch fine-tune's gain and wall-time ratios within a seed."""

from __future__ import annotations

from typing import Any

from bench.finetune import summary


def _record(variant: str, seed: int, f1: float, total_s: float | None) -> dict[str, Any]:
    return {
        "variant": variant,
        "seed": seed,
        "pick": None if variant == "base" else "wrong",
        "f1": f1,
        "total_s": total_s,
        "epoch_s": 1.0,
        "templates_s": 0.5,
        "train_images": 64,
        "cpu": "AMD EPYC",
        "threads": 1,
        "load_1min": 2.0,
    }


def test_summary_scores_each_seed_against_its_own_model() -> None:
    records = [
        _record("base", 0, 0.90, 100.0),
        _record("base", 1, 0.80, None),  # resumed: no time
        _record("ep10", 0, 0.94, 200.0),
        _record("ep10", 1, 0.84, 100.0),
        _record("ep2-frozen", 0, 0.93, 20.0),
        _record("ep2-frozen", 1, 0.83, 10.0),
    ]
    lines = {line.split()[0]: line for line in summary(records).splitlines()}
    frozen = lines["ep2-frozen"]
    assert "+3.0" in frozen and "75%" in frozen and "0.10" in frozen
    assert "100%" in lines["ep10"] and "1.00" in lines["ep10"]
    assert "100 s mean over 1 seed(s)" in lines["first"]
