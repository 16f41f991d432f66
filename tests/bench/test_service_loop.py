"""The service-loop bench's pure parts: scoring a /predict answer against true cells, the
round's timings from the service's timestamps, resuming, the summary over seeds, and
the smoke mode's sizes. The run itself needs a trained service (``--quick``, minutes)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench.service_loop import (
    QUICK,
    Sizes,
    grid_of,
    main,
    parse_args,
    pending_seeds,
    round_line,
    score_grids,
    since,
    sizes_of,
    summary,
)

CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]


def answer(labels: list[list[str]]) -> dict[str, Any]:
    patches = [
        {"row": r, "col": c, "label": label}
        for r, row in enumerate(labels)
        for c, label in enumerate(row)
    ]
    return {"image": "a.jpg", "rows": len(labels), "cols": len(labels[0]), "patches": patches}


def test_a_predict_answer_becomes_a_grid_of_class_indices() -> None:
    grid = grid_of(answer([["Ferny", "Background"], ["Strappy", "Rounded"]]), CLASSES)
    assert grid.tolist() == [[1, 0], [3, 2]]


def test_an_answer_missing_a_cell_stops_the_bench() -> None:
    partial = answer([["Ferny", "Background"]])
    partial["patches"].pop()
    with pytest.raises(SystemExit, match="leaves cells out"):
        grid_of(partial, CLASSES)


def test_scores_every_true_cell_with_class_weighted_f1() -> None:
    truth = {"a": {(0, 0): 1, (0, 1): 0}, "b": {(0, 0): 3, (0, 1): 3}}
    right = {"a": np.array([[1, 0]]), "b": np.array([[3, 3]])}
    assert score_grids(truth, right, CLASSES).f1 == pytest.approx(1.0)
    half = {"a": np.array([[1, 0]]), "b": np.array([[0, 0]])}
    report = score_grids(truth, half, CLASSES)
    assert report.accuracy == pytest.approx(0.5)
    assert 0.0 < report.f1 < 1.0


def test_timings_read_the_services_utc_stamps() -> None:
    start = 1_800_000_000.0  # 2027-01-15T08:00:00Z
    assert since(start, "2027-01-15T08:00:12.5") == 12.5
    assert since(start, "2027-01-15T08:00:12.5+00:00") == 12.5
    assert since(start, None) is None


def record(seed: int, f1s: list[float], sizes: Sizes, promoted: list[bool]) -> dict[str, Any]:
    rounds = [
        {
            "round": n,
            "test_f1": f1,
            "test_binary_f1": f1,
            "promoted": up,
            "to_serving_s": 10.0 * (seed + 1) if up else None,
            "to_maps_s": 12.0 if up else None,
            "outcome": "Kept the current model: it scored 2.0 F1 points lower",
            "serving": "SeaFeats #1",
            "trainings": [
                {
                    "job_id": 2 * n + 1,
                    "decision": "promoted" if up else "kept",
                    "reviewed_cells": 40 * n,
                    "training_set_hash": f"h{n}",
                }
            ],
            "ece": 0.1 * (seed + 1) if n else None,
            "ece_before": 0.2,
            "ece_cells": 80,
            "ece_why": "needs at least 20 reviewed cells",
            "reviewed_images": 8 * n,
            "held_out_reviewed": 2 * n,
            "cpu": "AMD EPYC",
            "load_1min": 1.5,
        }
        for n, (f1, up) in enumerate(zip(f1s, promoted, strict=True))
    ]
    return {"seed": seed, "sizes": vars(sizes) | {}, "rounds": rounds, "cpu": "AMD EPYC"}


def test_summary_gives_mean_and_spread_per_round() -> None:
    sizes = Sizes(64, 40, 1, 8, None)
    runs = [
        record(0, [0.40, 0.50], sizes, [True, True]),
        record(1, [0.60, 0.58], sizes, [True, False]),
    ]
    lines = summary(runs).splitlines()
    assert "2 seed(s) [0, 1]" in lines[0] and "AMD EPYC" in lines[0]
    train, first = lines[2].split(), lines[3].split()
    assert train[:5] == ["Train", "50.0", "+-", "14.1", "(40.0-60.0)"]
    assert first[:5] == ["1", "54.0", "+-", "5.7", "(50.0-58.0)"]
    assert "1/2" in lines[3] and "10.0 +- 0.0" in lines[3]  # only the promoted round waits
    assert "0.150 +- 0.071 (n 2)" in lines[3]


def test_round_lines_say_what_the_service_did() -> None:
    sizes = Sizes(64, 40, 2, 8, None)
    kept = record(0, [0.4, 0.5, 0.45], sizes, [True, True, False])["rounds"]
    assert "from pressing Train to a model serving" in round_line(kept[0])
    assert "ECE not measured (needs at least 20" in round_line(kept[0])
    assert "10.0 s from the last save to the new model serving" in round_line(kept[1])
    line = round_line(kept[2])
    assert "kept the current model; test F1 45.0" in line
    assert "the service says: Kept the current model: it scored 2.0" in line
    assert "16 images reviewed (4 held out)" in line and "load 1.5" in line
    assert "trainings: #5 kept (80 reviewed cells);" in line
    twice = dict(
        kept[2], trainings=[*kept[2]["trainings"], dict(kept[2]["trainings"][0], job_id=6)]
    )
    assert "#5 kept (80 reviewed cells), #6 kept (80 reviewed cells), the same labels as #5" in (
        round_line(twice)
    )


def test_resume_skips_seeds_done_with_the_same_sizes(tmp_path: Path) -> None:
    sizes = sizes_of(parse_args(["--quick"]))
    other = Sizes(64, 40, 3, 8, None)
    done = [record(0, [0.5], sizes, [True]), record(1, [0.5], other, [True])]
    assert pending_seeds([0, 1, 2], sizes, done) == [1, 2]
    results = tmp_path / "r.jsonl"
    results.write_text("".join(json.dumps(r) + "\n" for r in done))
    ran: list[int] = []

    def fake_run(args: Any, run_sizes: Sizes, seed: int, work: Path) -> dict[str, Any]:
        ran.append(seed)
        return record(seed, [0.5, 0.6, 0.7], run_sizes, [True, True, False])

    argv = ["--quick", "--seeds", "0,1", "--workdir", str(tmp_path), "--results", str(results)]
    assert main(argv, run=fake_run) == 0
    assert ran == [1]
    assert len(results.read_text().splitlines()) == 3


def test_quick_is_a_smoke_size_and_sizes_are_checked() -> None:
    args = parse_args(["--quick"])
    assert (args.train_images, args.rounds, args.per_round, args.epochs) == (
        QUICK["train_images"],
        QUICK["rounds"],
        QUICK["per_round"],
        1,
    )
    assert args.seeds == "0"
    assert parse_args(["--quick", "--per-round", "8"]).per_round == 8
    full = parse_args([])
    assert (full.train_images, full.test_images, full.rounds, full.per_round) == (64, 40, 3, 8)
    assert full.epochs is None and full.seeds == "0,1,2"
    with pytest.raises(SystemExit):
        parse_args(["--per-round", "0"])
