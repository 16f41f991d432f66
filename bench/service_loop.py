"""Human-in-the-loop through the running service: review what the queue puts first, and
let the service retrain, score, promote (or keep) and serve by itself, at its defaults.

``bench/loop.py`` measures corrections at the ML-library level; this drives a real
``seagrass serve`` (a fresh installation: SQLite, the embedded broker and worker) through
the HTTP API as the web UI does. Per seed:

1. The hard survey (``bench.hard_survey``) with true cells: ``--train-images`` photos to
   upload and ``--test-images`` that the service never stores.
2. A project (5 x 8 grid, the default classes); the training photos are uploaded and
   tagged with their folder's class, and Train is pressed as the Train screen presses it
   (``POST /projects/{id}/train`` with an empty body); the bench waits for the chain.
3. The test photos go through ``POST /predict`` with the bench's API token (synchronous
   inference stores nothing, so no test photo can join a training) and are scored against
   their true cells: class-weighted F1 over the four classes, as ``bench/recipes.py``.
4. ``--rounds`` rounds: the review queue's top ``--per-round`` images (the Review
   screen's ``GET /projects/{id}/review-queue``, images set aside for scoring included
   where the queue puts them) get their true cells saved through ``PUT
   /images/{id}/cells``, each image in one save, as a reviewer would. Then nothing is
   pressed: the retraining policy's trigger starts a training once enough images are
   newly reviewed, the new model is scored on the held-out reviewed images and promoted
   or kept, and the maps are redone. The bench waits until the service is idle (no
   training running, due or deciding, no job queued or running), then prints the test F1
   of what serves, the seconds from the round's last save to the model it ends with being
   promoted (and to every map being redone), or "kept the current model" with the
   service's reason, the serving model's expected calibration error on held-out reviewed
   cells (its version's ``metrics.calibration``), and how many images are reviewed.

Timings are printed with the CPU model and the load average. Results are appended to a
JSON lines file, one line per seed; a rerun skips the seeds it holds for the same sizes.

    .venv/bin/python -m bench.service_loop                     # 3 seeds, 64 + 40 photos
    .venv/bin/python -m bench.service_loop --quick             # a smoke run (minutes)
    .venv/bin/python -m bench.service_loop --summary results.jsonl
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from bench.first_map import Stages, wait_job
from bench.hard_survey import make_hard_survey
from bench.live_service import (
    database_url,
    free_port,
    installation_env,
    seed_user,
    start_serve,
    stop_serve,
    tag_by_folder,
    upload_photos,
)
from ml.device import cpu_model
from ml.labels import CellLabels, read_cell_labels
from ml.metrics import Report, classification_report

ROWS, COLS = 5, 8
TRAIN_KINDS = ("train_seafeats", "train_seaclip")
# retraining-status states in which the service is still on its way to a decision.
BUSY_STATES = ("running", "due")
# Idle polls in a row before a round is over: a training's decision, the next training
# it starts and the map refresh follow each other within a poll or two.
QUIET_POLLS = 3
POLL_S = 1.0


@dataclass(frozen=True)
class Sizes:
    """What a seed's run depends on besides its seed: a rerun with other sizes is
    another experiment, resumed and summarised apart."""

    train_images: int
    test_images: int
    rounds: int
    per_round: int
    epochs: int | None  # None: Train's and the retraining policy's own


# ------------------------------------------------------------------ pure parts


def score_grids(truth: CellLabels, grids: dict[str, np.ndarray], classes: Sequence[str]) -> Report:
    """Every true cell of every image against the predicted grid of that image."""
    y_true: list[int] = []
    y_pred: list[int] = []
    for key, cells in truth.items():
        grid = grids[key]
        for (row, col), label in sorted(cells.items()):
            y_true.append(label)
            y_pred.append(int(grid[row, col]))
    return classification_report(np.asarray(y_true), np.asarray(y_pred), list(classes))


def grid_of(prediction: dict[str, Any], classes: Sequence[str]) -> np.ndarray:
    """A ``/predict`` answer's most probable class per cell, as class indices."""
    grid = np.full((prediction["rows"], prediction["cols"]), -1, dtype=np.int64)
    for patch in prediction["patches"]:
        grid[patch["row"], patch["col"]] = classes.index(patch["label"])
    if (grid < 0).any():
        raise SystemExit(f"{prediction['image']}: the answer leaves cells out")
    return grid


def epoch_seconds(stamp: str | None) -> float | None:
    """An API timestamp as seconds since the epoch (the service writes UTC)."""
    if not stamp:
        return None
    when = dt.datetime.fromisoformat(stamp)
    if when.tzinfo is None:
        when = when.replace(tzinfo=dt.UTC)
    return when.timestamp()


def since(start: float | None, stamp: str | None) -> float | None:
    end = epoch_seconds(stamp)
    return None if start is None or end is None else round(end - start, 1)


def spread(values: Sequence[float]) -> str:
    """Mean +- standard deviation (min-max); "-" without values."""
    if not values:
        return "-"
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.mean(values):.1f} +- {sd:.1f} ({min(values):.1f}-{max(values):.1f})"


def round_line(record: dict[str, Any]) -> str:
    """One round's figures in a line, as printed after it."""
    if record["round"] == 0:
        head = f"after Train: {record['trainings'][0]['decision'] if record['trainings'] else ''}"
        timing = f"{record['to_serving_s']} s from pressing Train to a model serving"
    elif record["promoted"]:
        head = f"round {record['round']}: promoted"
        timing = (
            f"{record['to_serving_s']} s from the last save to the new model serving, "
            f"{record['to_maps_s']} s to every map redone"
        )
    else:
        head = f"round {record['round']}: kept the current model"
        timing = f"the service says: {record['outcome']}"
    ece = record["ece"]
    calibration = (
        f"ECE {ece:.3f} ({record['ece_before']:.3f} before temperature) on "
        f"{record['ece_cells']} held-out cells"
        if ece is not None
        else f"ECE not measured ({record['ece_why']})"
    )
    trainings = ", ".join(
        training_words(t, record["trainings"][:n]) for n, t in enumerate(record["trainings"])
    )
    return (
        f"{head}; test F1 {100 * record['test_f1']:.1f} "
        f"(binary {100 * record['test_binary_f1']:.1f}) "
        f"of {record['serving']}; {timing}; {calibration}; {record['reviewed_images']} images "
        f"reviewed ({record['held_out_reviewed']} held out); trainings: {trainings or 'none'}; "
        f"{record['cpu']}, load {record['load_1min']}"
    )


def training_words(training: dict[str, Any], earlier: Sequence[dict[str, Any]]) -> str:
    """'#6 kept (280 reviewed cells)', saying so when an earlier training of the round
    learnt from the very same labels."""
    cells = training.get("reviewed_cells")
    words = f"#{training['job_id']} {training['decision']}"
    if cells is not None:
        words += f" ({cells} reviewed cells)"
    twin = [
        e["job_id"]
        for e in earlier
        if training.get("training_set_hash")
        and e.get("training_set_hash") == training["training_set_hash"]
    ]
    if twin:
        words += f", the same labels as #{twin[-1]}"
    return words


def summary(records: Sequence[dict[str, Any]]) -> str:
    """Mean and spread over seeds of each figure per round, one block per set of sizes."""
    groups: dict[str, dict[int, dict[str, Any]]] = {}
    for record in records:
        groups.setdefault(json.dumps(record["sizes"], sort_keys=True), {})[record["seed"]] = record
    lines = []
    for sizes, by_seed in groups.items():
        runs = list(by_seed.values())
        loads = sorted(r["load_1min"] for run in runs for r in run["rounds"]) or [0.0]
        lines.append(
            f"sizes {sizes}: {len(runs)} seed(s) {sorted(by_seed)}; {runs[0]['cpu']}, "
            f"load average {loads[0]}-{loads[-1]} at the rounds' ends"
        )
        lines.append(
            f"  {'round':<6} {'test F1 mean +- sd (min-max)':<28} {'promoted':>8}  "
            f"{'s to serving (promoted)':<26} {'ECE':<26} {'reviewed':>8} {'trainings':>9}"
        )
        for index in range(max(len(run["rounds"]) for run in runs)):
            rounds = [run["rounds"][index] for run in runs if len(run["rounds"]) > index]
            promoted = [r for r in rounds if r["promoted"]]
            waits = [r["to_serving_s"] for r in promoted if r["to_serving_s"] is not None]
            eces = [r["ece"] for r in rounds if r["ece"] is not None]
            label = "Train" if index == 0 else str(index)
            lines.append(
                f"  {label:<6} {spread([100 * r['test_f1'] for r in rounds]):<28} "
                f"{len(promoted):>3}/{len(rounds):<4}  "
                f"{spread(waits):<26} "
                f"{spread_3(eces):<26} "
                f"{statistics.mean(r['reviewed_images'] for r in rounds):>8.1f} "
                f"{statistics.mean(len(r['trainings']) for r in rounds):>9.1f}"
            )
    return "\n".join(lines)


def spread_3(values: Sequence[float]) -> str:
    """``spread`` for figures in 0..1 shown with three decimals, with their count."""
    if not values:
        return "- (not measured)"
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.mean(values):.3f} +- {sd:.3f} (n {len(values)})"


def read_results(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def pending_seeds(seeds: Sequence[int], sizes: Sizes, done: Sequence[dict[str, Any]]) -> list[int]:
    """The seeds the results file does not hold for these sizes yet."""
    held = {r["seed"] for r in done if r["sizes"] == asdict(sizes)}
    return [s for s in seeds if s not in held]


# ------------------------------------------------------------------ the service


class Project:
    """The bench's project on the running service, through its API."""

    def __init__(self, client: httpx.Client, api: str, project_id: int, classes: list[str]):
        self.client, self.api, self.id, self.classes = client, api, project_id, classes
        self.url = f"{api}/projects/{project_id}"

    def get(self, path: str, **params: Any) -> Any:
        return self.client.get(f"{self.url}{path}", params=params).raise_for_status().json()

    def jobs(self, **params: Any) -> list[dict[str, Any]]:
        return list(self.get("/jobs", limit=200, **params)["items"])

    def serving(self) -> dict[str, Any]:
        """What serves (``GET /train``'s ``serving``) and its registry version."""
        answer = dict(self.get("/train")["serving"])
        version_id = answer.get("version_id")
        answer["version"] = self.get(f"/models/{version_id}") if version_id else None
        return answer

    def predict(self, data: bytes, name: str) -> dict[str, Any]:
        answer = self.client.post(
            f"{self.api}/predict",
            params={"project_id": self.id},
            files={"file": (name, data, "image/jpeg")},
        )
        return dict(answer.raise_for_status().json())


def score_test_photos(project: Project, root: Path, truth: CellLabels) -> dict[str, float]:
    """What serves, on the test photos through ``/predict``, against their true cells."""
    started = time.perf_counter()
    grids = {
        key: grid_of(project.predict((root / key).read_bytes(), Path(key).name), project.classes)
        for key in truth
    }
    report = score_grids(truth, grids, project.classes)
    return {
        "test_f1": report.f1,
        "test_binary_f1": report.presence_f1,
        "predict_s": round(time.perf_counter() - started, 1),
    }


def save_true_cells(project: Project, image_id: int, cells: dict[tuple[int, int], int]) -> Any:
    """Every cell of the image as a reviewer paints it, in one save (as the Review screen
    sends it, on the version it read)."""
    state = project.client.get(f"{project.api}/images/{image_id}/cells").raise_for_status()
    body = {
        "base_version": state.json()["version"],
        "cells": [
            {"row": r, "col": c, "label": label, "source": "human", "from_prediction": False}
            for (r, c), label in sorted(cells.items())
        ],
    }
    saved = project.client.put(f"{project.api}/images/{image_id}/cells", json=body)
    return saved.raise_for_status().json()


def settle(project: Project, timeout_s: float, started: float) -> dict[str, Any]:
    """Wait until the service is idle: no training running, due or deciding, no job
    queued or running, for ``QUIET_POLLS`` polls in a row. Prints each new status."""
    deadline = time.monotonic() + timeout_s
    quiet, said = 0, ""
    while time.monotonic() < deadline:
        status = project.get("/retraining-status")
        active = project.jobs(state=["queued", "running"])
        text = status["text"] + "".join(
            f"; job #{j['id']} {j['kind']} {j['state']}" for j in active
        )
        if text != said:
            print(f"    [{time.time() - started:7.1f} s] {text}", flush=True)
            said = text
        busy = status["state"] in BUSY_STATES or bool(active)
        quiet = 0 if busy else quiet + 1
        if quiet >= QUIET_POLLS:
            return dict(status)
        time.sleep(POLL_S)
    raise SystemExit(f"the service was still busy after {timeout_s:.0f} s: {said}")


def trainings_after(project: Project, job_id: int) -> list[dict[str, Any]]:
    """The trainings (not Train's chain) newer than job ``job_id``, oldest first, each
    with what its model learnt from (reviewed cells, and the training set's hash: two
    trainings with one hash learnt from the same labels)."""
    found = [j for j in project.jobs(kind=list(TRAIN_KINDS)) if j["id"] > job_id]
    out = []
    for job in sorted(found, key=lambda j: int(j["id"])):
        version_id = (job["result"] or {}).get("model_version_id")
        learnt = project.get(f"/models/{version_id}")["training_set"] if version_id else {}
        out.append(
            {
                **training_of(job),
                "reviewed_cells": learnt.get("num_reviewed_cells"),
                "training_set_hash": learnt.get("hash"),
            }
        )
    return out


def training_of(j: dict[str, Any]) -> dict[str, Any]:
    """What a training job's row says about its outcome."""
    return {
        "job_id": j["id"],
        "kind": j["kind"],
        "state": j["state"],
        "decision": (j["result"] or {}).get("held_out_decision") or j["state"],
        "reason": (j["result"] or {}).get("decision_reason") or j.get("error") or "",
        "model_version_id": (j["result"] or {}).get("model_version_id"),
        "predict_job_ids": (j["result"] or {}).get("predict_job_ids") or [],
        "created_at": j["created_at"],
        "started_at": j["started_at"],
        "finished_at": j["finished_at"],
    }


def latest_job_id(project: Project) -> int:
    jobs = project.jobs()
    return max((int(j["id"]) for j in jobs), default=0)


def round_record(
    project: Project,
    number: int,
    before: dict[str, Any] | None,
    start_at: float,
    trainings: list[dict[str, Any]],
    status: dict[str, Any],
    scores: dict[str, float],
) -> dict[str, Any]:
    """The figures of a round that ended with the service idle. ``before``: what served
    when the round began (None before Train); ``start_at``: when the last save was
    answered (or Train was pressed), in seconds since the epoch."""
    now = project.serving()
    version = now["version"] or {}
    promoted = version.get("id") is not None and (
        before is None or version.get("id") != (before["version"] or {}).get("id")
    )
    maps = [
        project.get(f"/jobs/{job_id}")["finished_at"]
        for t in trainings
        for job_id in t["predict_job_ids"]
    ]
    calibration = (version.get("metrics") or {}).get("calibration") or {}
    checked = bool(calibration.get("checked"))
    held = project.get("/retraining-policy")["held_out"]
    outcome = status.get("outcome") or {}
    return {
        "round": number,
        "serving": now["label"],
        "serving_version_id": version.get("id"),
        "promoted": promoted,
        "to_serving_s": since(start_at, version.get("promoted_at")) if promoted else None,
        "to_maps_s": max(
            (s for s in (since(start_at, m) for m in maps) if s is not None), default=None
        ),
        "outcome": outcome.get("text", status.get("text", "")),
        "status": status.get("text", ""),
        "trainings": trainings,
        "ece": calibration.get("ece") if checked else None,
        "ece_before": calibration.get("ece_before") if checked else None,
        "ece_cells": calibration.get("cells"),
        "ece_why": calibration.get("why") or ("no calibration record" if not calibration else ""),
        "temperature": calibration.get("temperature"),
        "reviewed_images": held["reviewed_images"],
        "held_out_reviewed": held["held_out_images"],
        **scores,
        "cpu": cpu_model(),
        "load_1min": round(os.getloadavg()[0], 1),
    }


def review_round(
    project: Project, per_round: int, truth: CellLabels, keys: dict[int, str]
) -> tuple[list[dict[str, Any]], float]:
    """The queue's top ``per_round`` images get their true cells; returns what each save
    answered and when the last one was answered (seconds since the epoch)."""
    queue = project.get("/review-queue", limit=per_round)
    saves = []
    last_at = time.time()
    for item in queue["items"][:per_round]:
        key = keys[item["image_id"]]
        answer = save_true_cells(project, item["image_id"], truth[key])
        last_at = time.time()
        saves.append(
            {
                "image": key,
                "for_scoring": item["for_scoring"],
                "trainings_started": answer.get("trainings_started") or {},
            }
        )
    return saves, last_at


def run_seed(args: argparse.Namespace, sizes: Sizes, seed: int, work: Path) -> dict[str, Any]:
    """One seed from an empty installation to the last round; the record to keep."""
    began = time.time()
    # Two surveys from the seed, so the test photos are never the training photos.
    train = make_hard_survey(work / "train", images=sizes.train_images, seed=2 * seed)
    test = make_hard_survey(work / "test", images=sizes.test_images, seed=2 * seed + 1)
    data_dir = work / "installation"
    data_dir.mkdir()
    token = seed_user(database_url(data_dir), "service-loop")
    threads = {} if args.threads == 0 else {"torch_threads": str(args.threads)}
    env = installation_env(
        data_dir,
        # The bench's own 40 predictions a round would pass the per-user rate limit.
        predict_rate_per_minute="0",
        **{f"worker_{k}": v for k, v in threads.items()},
        **{f"api_{k}": v for k, v in threads.items()},
    )
    port = free_port()
    server = start_serve(env, port, work / "serve.log")
    api = f"http://127.0.0.1:{port}/api/v1"
    rounds: list[dict[str, Any]] = []
    try:
        with httpx.Client(headers={"Authorization": f"Bearer {token}"}, timeout=600) as client:
            created = client.post(
                f"{api}/projects",
                json={"name": f"service loop {seed}", "grid_rows": ROWS, "grid_cols": COLS},
            ).raise_for_status()
            classes = [c["name"] for c in created.json()["classes"]]
            project = Project(client, api, int(created.json()["id"]), classes)
            photos = sorted(train.root.rglob("*.jpg"))
            payloads = [
                (p.relative_to(train.root).as_posix(), p.name, p.read_bytes()) for p in photos
            ]
            image_ids = upload_photos(client, project.url, payloads)
            tag_by_folder(client, project.url, image_ids)
            if sizes.epochs is not None:
                # Smoke runs only: Train and the automatic retraining both read the policy.
                policy = {"train_params": {"seafeats": {"epochs": sizes.epochs}}}
                client.put(f"{project.url}/retraining-policy", json=policy).raise_for_status()
            truth_train = read_cell_labels(train.cells_csv, classes)
            truth_test = read_cell_labels(test.cells_csv, classes)
            keys = {i: key for key, i in image_ids.items()}
            print(f"seed {seed}: {len(image_ids)} photos uploaded and tagged; Train", flush=True)
            pressed_at = time.time()
            job = project.client.post(f"{project.url}/train", json={}).raise_for_status()
            chain = job.json()["job"]
            url = f"{project.url}/jobs/{chain['id']}"
            chain = wait_job(client, url, Stages(), "Train", args.timeout)
            status = settle(project, args.timeout, pressed_at)
            record = round_record(
                project, 0, None, pressed_at, trainings_after(project, 0), status,
                score_test_photos(project, test.root, truth_test),
            )  # fmt: skip
            # Train's chain maps every photo itself, as its last step.
            record["to_maps_s"] = since(pressed_at, chain["finished_at"])
            rounds.append(record)
            print("  " + round_line(record), flush=True)
            for number in range(1, sizes.rounds + 1):
                before = project.serving()
                last_job = latest_job_id(project)
                saves, last_at = review_round(project, sizes.per_round, truth_train, keys)
                scoring = sum(s["for_scoring"] for s in saves)
                print(
                    f"  round {number}: saved {len(saves)} images ({scoring} set aside for "
                    "scoring) with their true cells",
                    flush=True,
                )
                status = settle(project, args.timeout, last_at)
                record = round_record(
                    project, number, before, last_at, trainings_after(project, last_job),
                    status, score_test_photos(project, test.root, truth_test),
                )  # fmt: skip
                record["saves"] = saves
                rounds.append(record)
                print("  " + round_line(record), flush=True)
    finally:
        stop_serve(server)
    return {
        "bench": "service_loop",
        "seed": seed,
        "sizes": asdict(sizes),
        "threads": args.threads,
        "rounds": rounds,
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "total_s": round(time.time() - began, 1),
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


# ------------------------------------------------------------------ command line


QUICK = {"train_images": 12, "test_images": 4, "rounds": 2, "per_round": 5, "epochs": 1}


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0,1,2", help="comma-separated survey seeds")
    parser.add_argument("--train-images", type=int, default=64)
    parser.add_argument("--test-images", type=int, default=40)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--per-round", type=int, default=8, help="images reviewed per round")
    parser.add_argument(
        "--epochs",
        type=int,
        default=None,
        help="SeaFeats epochs (smoke runs only; default: Train's)",
    )
    parser.add_argument(
        "--threads", type=int, default=1, help="torch threads of the server (0: its default)"
    )
    parser.add_argument("--timeout", type=float, default=3600, help="per wait, seconds")
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/seagrass-service-loop"))
    parser.add_argument("--results", type=Path, default=None, help="JSON lines file to append")
    parser.add_argument(
        "--quick",
        action="store_true",
        help="smoke run: "
        + ", ".join(f"{k.replace('_', '-')} {v}" for k, v in QUICK.items())
        + ", seed 0",
    )
    parser.add_argument(
        "--summary", type=Path, nargs="+", default=None, help="only summarise these files"
    )
    args = parser.parse_args(argv)
    if args.quick:
        # The smoke sizes as defaults: a flag given beside --quick still wins.
        parser.set_defaults(**QUICK, seeds="0")
        args = parser.parse_args(argv)
    for name in ("train_images", "test_images", "per_round"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1")
    if args.rounds < 0 or (args.epochs is not None and args.epochs < 1):
        parser.error("--rounds must be at least 0 and --epochs at least 1")
    return args


def sizes_of(args: argparse.Namespace) -> Sizes:
    return Sizes(args.train_images, args.test_images, args.rounds, args.per_round, args.epochs)


def main(argv: list[str] | None = None, run: Callable[..., dict[str, Any]] = run_seed) -> int:
    args = parse_args(argv)
    if args.summary is not None:
        print(summary([r for path in args.summary for r in read_results(path)]))
        return 0
    sizes = sizes_of(args)
    args.workdir.mkdir(parents=True, exist_ok=True)
    results = args.results or args.workdir / ("quick.jsonl" if args.quick else "results.jsonl")
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    todo = pending_seeds(seeds, sizes, read_results(results))
    print(
        f"service loop: {asdict(sizes)}, seeds {seeds} ({len(seeds) - len(todo)} already in "
        f"{results}); {cpu_model()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}",
        flush=True,
    )
    for seed in todo:
        with tempfile.TemporaryDirectory(prefix=f"seed{seed}-", dir=args.workdir) as tmp:
            record = run(args, sizes, seed, Path(tmp))
        with results.open("a", encoding="utf-8") as handle:
            handle.write(json.dumps(record) + "\n")
    print(summary([r for r in read_results(results) if r["sizes"] == asdict(sizes)]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
