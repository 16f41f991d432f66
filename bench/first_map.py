"""Time to a first map: a 64-image survey through a real ``seagrass serve``, from the
first upload to a prediction on every image, at the service's default settings.

A fresh installation folder (SQLite, local files, the embedded broker and worker that
``seagrass serve`` starts) holds one user with an API token; everything else goes
through the HTTP API as the web UI sends it: create a project (5 x 8 grid), upload the
photos in batches, tag each with its image-level class, start ``train_seafeats`` with
no parameters (the service's defaults), and wait for the prediction job that the
project's first model starts on every image. The map is then scored against the
survey's true cells (weighted F1 over the four classes and binary F1 over every image,
the held-out ones included).

Where the time goes is printed per stage: upload, tagging, training (queue wait, data
preparation, each epoch as the job reports it, registration) and prediction. The
photos are the photographic bench's composites (``bench.photographic``, real textures,
96 px cells, 768x480 PNG) unless ``--native`` upscales them to 4624x2600 JPEGs.

    .venv/bin/python -m bench.first_map                 # 64 images, the reported run
    .venv/bin/python -m bench.first_map --images 8      # a smoke run
"""

from __future__ import annotations

import argparse
import datetime as dt
import io
import os
import re
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import torch
from PIL import Image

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
from ml.device import cpu_has_fast_bf16, cpu_model
from ml.labels import read_cell_labels
from ml.metrics import classification_report


def photo_bytes(path: Path, native: bool) -> tuple[str, bytes]:
    if not native:
        return path.name, path.read_bytes()
    with Image.open(path) as image:
        big = image.convert("RGB").resize((4624, 2600), Image.Resampling.BICUBIC)
    buffer = io.BytesIO()
    big.save(buffer, format="JPEG", quality=92)
    return path.with_suffix(".jpg").name, buffer.getvalue()


class Stages:
    """Wall-clock marks since the first upload."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.marks: list[tuple[str, float]] = []

    def mark(self, name: str) -> float:
        now = time.perf_counter() - self.start
        self.marks.append((name, now))
        # Printed as it happens too: a run stopped early still shows where the time went.
        print(f"    [{now:7.1f} s] {name}", flush=True)
        return now


def print_eta_check(label: str, etas: list[tuple[str, float, float]], ended: float) -> None:
    """The remaining time the job's ETA promised at each epoch against what it took."""
    if not etas:
        return
    print(f"\n{label}: ETA shown at each epoch's start vs the time it really took to the end")
    for epoch, at, eta in etas:
        shown, took = eta - at, ended - at
        error = f"{100 * (shown - took) / took:+.0f} %" if took > 0 else "-"
        print(f"  {epoch:>14s}: shown {shown:7.1f} s, took {took:7.1f} s, error {error}")


def wait_job(
    client: httpx.Client, url: str, stages: Stages, label: str, timeout_s: float
) -> dict[str, Any]:
    """Poll a job until it ends, marking each new stage or message it reports."""
    deadline = time.monotonic() + timeout_s
    seen: set[tuple[str, str]] = set()
    # (when, the ETA the job showed then) at each epoch's first step, to check the ETA.
    etas: list[tuple[str, float, float]] = []
    while time.monotonic() < deadline:
        job = client.get(url).raise_for_status().json()
        message = job["message"]
        # Per-batch messages ("epoch 3/10, step 2/17, loss ...") mark each epoch once.
        epoch = re.search(r"epoch \d+/\d+", message)
        key = (job["stage"], epoch.group(0) if epoch else message)
        if job["state"] == "running" and key not in seen:
            seen.add(key)
            stages.mark(f"{label}: {job['stage']} {message}".strip())
            if epoch and job.get("eta_at"):
                eta = dt.datetime.fromisoformat(job["eta_at"]).timestamp()
                etas.append((epoch.group(0), time.time(), eta))
        if job["state"] in ("succeeded", "failed", "cancelled"):
            stages.mark(f"{label}: {job['state']}")
            if job["state"] != "succeeded":
                raise SystemExit(f"{label} {job['state']}: {job.get('error')}")
            print_eta_check(label, etas, time.time())
            return dict(job)
        time.sleep(0.5)
    raise SystemExit(f"{label} did not finish within {timeout_s:.0f} s")


def run(args: argparse.Namespace, work: Path) -> None:
    from bench.photographic import make_photographic_survey

    survey = make_photographic_survey(work / "survey", images=args.images, seed=args.seed)
    data_dir = work / "installation"
    data_dir.mkdir()
    token = seed_user(database_url(data_dir), "first-map")
    env = installation_env(data_dir)
    port = free_port()
    booted = time.perf_counter()
    server = start_serve(env, port, work / "serve.log")
    print(f"seagrass serve up in {time.perf_counter() - booted:.1f} s (not counted)", flush=True)
    photos = sorted(survey.root.rglob("*.png"))
    payloads = [
        (p.relative_to(survey.root).as_posix(), *photo_bytes(p, args.native)) for p in photos
    ]
    api = f"http://127.0.0.1:{port}/api/v1"
    try:
        with httpx.Client(headers={"Authorization": f"Bearer {token}"}, timeout=120) as client:
            stages = Stages()
            project = client.post(f"{api}/projects", json={"name": "first map"}).raise_for_status()
            pid = project.json()["id"]
            classes = [c["name"] for c in project.json()["classes"]]
            image_ids = upload_photos(client, f"{api}/projects/{pid}", payloads)
            stages.mark(f"upload {len(payloads)} images")
            tag_by_folder(client, f"{api}/projects/{pid}", image_ids)
            stages.mark("tag every image")
            job = client.post(f"{api}/projects/{pid}/jobs", json={"kind": "train_seafeats"})
            train = wait_job(
                client, f"{api}/projects/{pid}/jobs/{job.raise_for_status().json()['id']}",
                stages, "train", args.timeout,
            )  # fmt: skip
            # The first model of a kind becomes active and predicts every image: the
            # training's result names that prediction job once it is queued.
            predict_ids = (train["result"] or {}).get("predict_job_ids") or []
            deadline = time.monotonic() + 60
            while not predict_ids and time.monotonic() < deadline:
                time.sleep(0.5)
                url = f"{api}/projects/{pid}/jobs/{train['id']}"
                predict_ids = (client.get(url).json()["result"] or {}).get("predict_job_ids") or []
            predict_id = predict_ids[0] if predict_ids else None
            if predict_id is None:
                raise SystemExit("the first model started no prediction job")
            wait_job(
                client, f"{api}/projects/{pid}/jobs/{predict_id}", stages, "predict", args.timeout
            )
            total = stages.marks[-1][1]
            report = score_map(
                client, f"{api}/projects/{pid}", survey.cells_csv, classes, image_ids
            )
            version_id = (train["result"] or {})["model_version_id"]
            version = client.get(f"{api}/projects/{pid}/models/{version_id}").raise_for_status()
            held_out = training_share(train, version.json())
    finally:
        stop_serve(server)
    print_stages(stages)
    print(
        f"\nTIME TO FIRST MAP: {total / 60:.1f} min for {len(payloads)} images "
        f"({'4624x2600 JPEG' if args.native else '768x480 PNG'}); {held_out}\n"
        f"first map vs true cells: F1 {100 * report.f1:.1f}, "
        f"binary F1 {100 * report.presence_f1:.1f}"
        f"\nCPU {cpu_model()} (bf16 units: {cpu_has_fast_bf16()}), {os.cpu_count()} cores, "
        f"load average before/after {args.load_before:.1f}/{os.getloadavg()[0]:.1f}",
        flush=True,
    )


def training_share(train: dict[str, Any], version: dict[str, Any]) -> str:
    """What the train job ran with and how many images it trained on."""
    trained_on = (version.get("training_set") or {}).get("num_images")
    return f"trained on {trained_on} images; train job inputs {train.get('inputs')}"


def score_map(
    client: httpx.Client,
    project: str,
    cells_csv: Path,
    classes: list[str],
    image_ids: dict[str, int],
) -> Any:
    truth = read_cell_labels(cells_csv, classes)
    y_true: list[int] = []
    y_pred: list[int] = []
    for key, image_id in image_ids.items():
        predictions = (
            client.get(f"{project}/images/{image_id}/predictions").raise_for_status().json()
        )
        if not predictions:
            raise SystemExit(f"{key} has no prediction")
        labels = np.asarray(predictions[-1]["labels"])
        for (row, col), label in truth[key].items():
            y_true.append(label)
            y_pred.append(int(labels[row, col]))
    return classification_report(np.asarray(y_true), np.asarray(y_pred), classes)


def print_stages(stages: Stages) -> None:
    print("\nwhere the time goes (seconds since the first upload; step = since the last mark)")
    last = 0.0
    for name, at in stages.marks:
        print(f"  {at:8.1f}  {at - last:+8.1f}  {name}")
        last = at


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0, help="survey seed")
    parser.add_argument("--native", action="store_true", help="upload 4624x2600 JPEGs")
    parser.add_argument("--timeout", type=float, default=3600, help="per job, seconds")
    parser.add_argument("--workdir", type=Path, default=None)
    args = parser.parse_args(argv)
    args.load_before = os.getloadavg()[0]
    print(
        f"time to first map: {args.images} images; {cpu_model()}, torch threads "
        f"{torch.get_num_threads()}, load average {args.load_before:.1f}",
        flush=True,
    )
    if args.workdir is not None:
        args.workdir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="seagrass-first-map-", dir=args.workdir) as tmp:
        run(args, Path(tmp))
    return 0


if __name__ == "__main__":
    sys.exit(main())
