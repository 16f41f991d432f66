"""Storage benchmark (a script, not a test): the local folder store against an S3 bucket
on a real S3 HTTP server on loopback (moto's server mode, as the tests use).

    .venv/bin/python bench/storage.py                 # 3 runs of each, both stores
    .venv/bin/python bench/storage.py --runs 5 --predict-images 200

For each store, in this one process, median of ``--runs``:
- put: the store alone, ``put_bytes`` of ``--upload-files`` new photos, MB/s.
- upload: ``--upload-files`` distinct JPEG photos (about 1.5 MB each) posted through the
  real upload route (in-process ASGI client: parse, check, store, rows), in requests
  of 8; MB/s of photo bytes. New photos every run, so nothing is deduplicated.
- predict: the predict job function over ``--predict-images`` stored images with a
  freshly loaded model (the bundle is read from the store each run), run the way a
  worker runs it (``run_job``); seconds and images/s.
- export: the export job (cells CSV of those images with their predictions) written to
  the store and read back as the download route does; seconds.
The ratio printed is S3 / local (over 1 = S3 slower). This process's CPU time per MB
put, and the S3 server's own CPU time, are printed too: the server runs on the same
cores, so on a small machine it slows the client. The database is SQLite in a temp
folder; loopback S3 has no network latency, so a real bucket adds its round trips to
every request on top of these figures.
"""

from __future__ import annotations

import argparse
import io
import os
import statistics
import sys
import tempfile
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT))

import numpy as np  # noqa: E402
from fastapi.testclient import TestClient  # noqa: E402
from PIL import Image  # noqa: E402

from app import migrate  # noqa: E402
from app.auth import service as auth_service  # noqa: E402
from app.config import Settings  # noqa: E402
from app.db import create_db_engine, make_sessionmaker  # noqa: E402
from app.flows.exporting import run_export  # noqa: E402
from app.flows.predicting import run_predict  # noqa: E402
from app.jobs.models import Job  # noqa: E402
from app.jobs.runner import run_job  # noqa: E402
from app.main import create_app  # noqa: E402
from app.serving.predictors import process_cache  # noqa: E402
from app.storage import Storage, get_storage  # noqa: E402
from ml.device import cpu_model  # noqa: E402
from tests.app.helpers import multipart, multipart_headers  # noqa: E402
from tests.support.factories import add_model_version, make_project  # noqa: E402
from tests.support.s3server import S3Server, start_server  # noqa: E402

UPLOAD_BATCH = 8


def photo(seed: int, size: tuple[int, int] = (1600, 1200)) -> bytes:
    """A JPEG of about 1.5 MB: smooth colour plus noise, distinct per seed."""
    rng = np.random.default_rng(seed)
    width, height = size
    base = np.linspace(0, 255, width, dtype=np.float32)[None, :, None]
    noise = rng.normal(0, 40, (height, width, 3)).astype(np.float32)
    pixels = np.clip(base * 0.5 + noise + rng.integers(0, 100), 0, 255).astype(np.uint8)
    out = io.BytesIO()
    Image.fromarray(pixels).save(out, format="JPEG", quality=90)
    return out.getvalue()


def store_settings(kind: str, root: Path, server: S3Server) -> Settings:
    values: dict[str, Any] = {
        "database_url": f"sqlite:///{root / 'seagrass.db'}",
        "storage_dir": root / "files",
        "secret_key": "bench",
        "log_level": "WARNING",
        "scratch_dir": root / "scratch",
        "max_request_bytes": 512 * 1024 * 1024,
    }
    if kind == "s3":
        bucket = server.make_bucket(f"bench-{uuid.uuid4().hex[:12]}")
        env = server.env(bucket)
        values.update(
            storage_url=env["SEAGRASS_STORAGE_URL"],
            s3_endpoint_url=env["SEAGRASS_S3_ENDPOINT_URL"],
            s3_region=env["SEAGRASS_S3_REGION"],
            s3_access_key_id=env["SEAGRASS_S3_ACCESS_KEY_ID"],
            s3_secret_access_key=env["SEAGRASS_S3_SECRET_ACCESS_KEY"],
        )
    return Settings(**values)


def median_of(runs: int, one: Callable[[int], float]) -> tuple[float, list[float]]:
    times = [one(run) for run in range(runs)]
    return statistics.median(times), times


def bench_upload(settings: Settings, files: int, runs: int) -> tuple[float, list[float]]:
    app = create_app(settings)
    with app.state.sessionmaker() as session:
        user = auth_service.create_user(
            session, f"{uuid.uuid4().hex}@bench.org", "pw-pw-pw-pw", may_create_projects=True
        )
        _, token = auth_service.create_api_token(session, user, "bench")
        session.commit()
    headers = {"Authorization": f"Bearer {token}"}
    rates: list[float] = []
    with TestClient(app) as client:
        pid = client.post("/api/v1/projects", json={"name": "up"}, headers=headers).json()["id"]
        warm = multipart([("files", "warm.jpg", photo(10**6))])
        client.post(
            f"/api/v1/projects/{pid}/images", content=warm, headers=multipart_headers(headers)
        )
        for run in range(runs):
            photos = [photo(run * 1000 + i) for i in range(files)]
            bodies = [
                multipart(
                    [("files", f"p{i}.jpg", p) for i, p in enumerate(photos[s : s + UPLOAD_BATCH])]
                )
                for s in range(0, files, UPLOAD_BATCH)
            ]
            started = time.perf_counter()
            for body in bodies:
                out = client.post(
                    f"/api/v1/projects/{pid}/images",
                    content=body,
                    headers=multipart_headers(headers),
                )
                assert out.status_code == 200, out.text
                assert all(f["status"] == "stored" for f in out.json()["files"]), out.text
            elapsed = time.perf_counter() - started
            rates.append(sum(map(len, photos)) / elapsed / 1e6)
    app.state.engine.dispose()
    return statistics.median(rates), rates


def bench_put(settings: Settings, files: int, runs: int) -> tuple[float, list[float]]:
    """The store alone: ``put_bytes`` of new photos one after another, MB/s."""
    store = get_storage(settings)
    rates: list[float] = []
    cpu_per_mb: list[float] = []
    for run in range(runs):
        photos = [photo(10**5 + run * 1000 + i) for i in range(files)]
        megabytes = sum(map(len, photos)) / 1e6
        started, cpu = time.perf_counter(), time.process_time()
        for data in photos:
            store.put_bytes(data)
        rates.append(megabytes / (time.perf_counter() - started))
        cpu_per_mb.append((time.process_time() - cpu) / megabytes * 1000)
    print(
        f"put on {store.__class__.__name__}: {statistics.median(cpu_per_mb):.1f} ms CPU per MB here"
    )
    return statistics.median(rates), rates


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (Linux)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def new_job(factory: Any, project_id: int, kind: str, inputs: dict[str, Any]) -> int:
    with factory() as session:
        job = Job(project_id=project_id, kind=kind, inputs=inputs)
        session.add(job)
        session.commit()
        return int(job.id)


def bench_jobs(
    settings: Settings, root: Path, images: int, runs: int
) -> dict[str, tuple[float, list[float]]]:
    factory = make_sessionmaker(create_db_engine(settings.database_url))
    store: Storage = get_storage(settings)
    with factory() as session:
        survey = make_project(session, store, root / "survey", images=images, seed=1)
        version = add_model_version(session, store, root, survey.project_id, status="active")

    def predict(run: int) -> float:
        process_cache(settings).clear()  # the bundle is fetched from the store every run
        job_id = new_job(
            factory,
            survey.project_id,
            "predict",
            {"model_version_id": version.id, "skip_existing": False},
        )
        started = time.perf_counter()
        state = run_job(factory, job_id, run_predict, settings)
        elapsed = time.perf_counter() - started
        with factory() as session:
            job = session.get(Job, job_id)
            assert state == "succeeded" and job is not None, (state, job and job.error)
            assert job.result is not None and job.result["predicted"] == images, job.result
        return elapsed

    def export(run: int) -> float:
        job_id = new_job(factory, survey.project_id, "export", {"format": "cells"})
        started = time.perf_counter()
        state = run_job(factory, job_id, run_export, settings)
        with factory() as session:
            job = session.get(Job, job_id)
            assert state == "succeeded" and job is not None and job.result, (state, job)
            key = str(job.result["file_key"])
        with store.open(key) as handle:  # what the download route streams
            size = sum(len(chunk) for chunk in iter(lambda: handle.read(1 << 16), b""))
        elapsed = time.perf_counter() - started
        assert size == job.result["size"]
        store.delete(key)  # the next run writes it again rather than finding it stored
        return elapsed

    return {"predict": median_of(runs, predict), "export": median_of(runs, export)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--upload-files", type=int, default=24)
    parser.add_argument("--predict-images", type=int, default=200)
    args = parser.parse_args()
    if min(args.runs, args.upload_files, args.predict_images) < 1:
        parser.error("--runs, --upload-files and --predict-images must be at least 1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    print(f"CPU: {cpu_model()} ({os.cpu_count()} cores); torch threads 1")
    print(f"runs {args.runs}; upload {args.upload_files} photos; predict {args.predict_images}")
    results: dict[str, dict[str, tuple[float, list[float]]]] = {}
    with tempfile.TemporaryDirectory(prefix="bench-storage-") as tmp:
        server = start_server(Path(tmp) / "s3.log")
        try:
            for kind in ("local", "s3"):
                root = Path(tmp) / kind
                root.mkdir()
                settings = store_settings(kind, root, server)
                migrate.upgrade(settings.database_url)
                server_cpu = cpu_seconds(server.process.pid)
                results[kind] = {
                    "put": bench_put(settings, args.upload_files, args.runs),
                    "upload": bench_upload(settings, args.upload_files, args.runs),
                }
                results[kind].update(bench_jobs(settings, root, args.predict_images, args.runs))
                if kind == "s3":
                    spent = cpu_seconds(server.process.pid) - server_cpu
                    print(f"the S3 server (moto, on these cores) used {spent:.1f} s of CPU")
        finally:
            server.stop()
    units = {"put": "MB/s", "upload": "MB/s", "predict": "s", "export": "s"}
    print(f"{'stage':<8} {'local':>10} {'s3':>10} {'s3/local':>9}   runs (local | s3)")
    for stage, unit in units.items():
        local, s3 = results["local"][stage], results["s3"][stage]
        ratio = s3[0] / local[0] if unit == "s" else local[0] / s3[0]
        runs = " ".join(f"{v:.2f}" for v in local[1]) + " | " + " ".join(f"{v:.2f}" for v in s3[1])
        print(
            f"{stage:<8} {local[0]:>8.2f}{unit:>2} {s3[0]:>8.2f}{unit:>2} {ratio:>8.2f}x   {runs}"
        )
    per_image = {k: results[k]["predict"][0] / args.predict_images * 1000 for k in results}
    print(
        f"predict per image: local {per_image['local']:.1f} ms, s3 {per_image['s3']:.1f} ms "
        "(the ratio is time, so for upload it is local MB/s over S3 MB/s)"
    )


if __name__ == "__main__":
    main()
