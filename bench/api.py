"""API benchmark (a script, not a test): listing latency, cells latency, upload speed.

    .venv/bin/python bench/api.py                 # start a server on a temp SQLite DB
    .venv/bin/python bench/api.py --images 2000   # smaller project

It seeds a project with N images straight into the database (bulk SQL through the
models; a subset of them backed by real files in storage), starts ``uvicorn`` on
loopback in a subprocess, then measures over HTTP with keep-alive clients:

- p50 / p99 latency of image list pages (first page, deep keyset pages, filters);
- p50 / p99 latency of getting one image's cells;
- upload throughput (MB/s) of 200 JPEGs of ~2 MB, in requests of 10 files, sent as
  the web UI sends them (two requests in flight, each on its own connection) and one
  request at a time, next to the raw write speed of the same bytes written and fsynced
  by plain Python into the same filesystem, and written with O_DIRECT (no page cache);
  after one warm-up request, five interleaved rounds (each measurement after
  ``os.sync()``), medians and per-round ratios.

Targets (issue 4): list p99 < 50 ms on SQLite; upload >= half the raw write speed.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import random
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from PIL import Image as PILImage

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from app.storage.directio import AlignedBuffers, fill, write_file  # noqa: E402

SITES = [f"site-{i:02d}" for i in range(20)]
ROWS, COLS = 5, 8
CLASSES = 4
MB = 1024 * 1024
# Upload requests the web UI keeps in flight (frontend/js/upload.js, UPLOADS_IN_FLIGHT).
WEB_UI_IN_FLIGHT = 2


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _noise_jpeg(target_bytes: int, seed: int) -> bytes:
    """A small JPEG of about ``target_bytes`` (noise compresses badly)."""
    rng = np.random.default_rng(seed)
    side = int(target_bytes**0.5)
    pixels = rng.integers(0, 256, size=(side * 3 // 4, side * 4 // 3, 3), dtype=np.uint8)
    out = io.BytesIO()
    PILImage.fromarray(pixels).save(out, format="JPEG", quality=90)
    return out.getvalue()


def _photo_jpeg(target_bytes: int, seed: int, size: tuple[int, int] = (4624, 2600)) -> bytes:
    """A survey-photo-like JPEG (DeepSeagrass size, smooth scene plus sensor noise),
    with the noise level tuned so the file is close to ``target_bytes``."""
    rng = np.random.default_rng(seed)
    width, height = size
    scene = PILImage.fromarray(rng.integers(0, 256, (26, 46, 3), dtype=np.uint8))
    base = np.asarray(scene.resize(size, PILImage.Resampling.BICUBIC), dtype=np.int16)
    noise = rng.normal(0, 1, (height, width, 1)).astype(np.float32)
    sigma, data = 5.0, b""
    for _ in range(4):
        pixels = np.clip(base + noise * sigma, 0, 255).astype(np.uint8)
        out = io.BytesIO()
        PILImage.fromarray(pixels).save(out, format="JPEG", quality=85)
        data = out.getvalue()
        if abs(len(data) - target_bytes) < 0.05 * target_bytes:
            break
        sigma *= (target_bytes / len(data)) ** 1.3
    return data


def _variant(jpeg: bytes, index: int) -> bytes:
    """The same JPEG with a distinct comment segment, so every file has its own hash."""
    text = f"bench image {index}".encode()
    segment = b"\xff\xfe" + (len(text) + 2).to_bytes(2, "big") + text
    return jpeg[:2] + segment + jpeg[2:]


# --- seeding -------------------------------------------------------------------


def seed(database_url: str, storage_dir: Path, n_images: int, n_files: int) -> dict[str, Any]:
    """Create user, token, project and ``n_images`` images; return ids and the token."""
    from sqlalchemy import insert

    from app import migrate
    from app.auth import service as auth_service
    from app.db import create_db_engine, make_sessionmaker, utcnow
    from app.images.models import Image
    from app.labels.models import ImageLabel, PatchLabel
    from app.models import load_all_models
    from app.projects import service as project_service
    from app.projects.schemas import ProjectCreate
    from app.storage import LocalStorage

    migrate.upgrade(database_url)
    load_all_models()
    engine = create_db_engine(database_url)
    factory = make_sessionmaker(engine)
    storage = LocalStorage(storage_dir)
    rng = random.Random(0)
    started = time.perf_counter()
    with factory() as session:
        user = auth_service.create_user(session, "bench@example.org", "bench-password")
        _, token = auth_service.create_api_token(session, user, "bench")
        project = project_service.create_project(session, ProjectCreate(name="bench"), user)
        session.commit()
        project_id, user_id = project.id, user.id

        # Real files for the first n_files images (small JPEGs: cells and thumbs work).
        real: list[tuple[str, int, int, int]] = []
        for index in range(n_files):
            data = _variant(_noise_jpeg(40_000, index), index)
            stored = storage.put_bytes(data)
            real.append((stored.key, 320, 240, stored.size))
        now = utcnow()
        rows = []
        for index in range(n_images):
            if index < n_files:
                key, width, height, size = real[index]
            else:
                key = hashlib.sha256(f"fake-{index}".encode()).hexdigest()
                width, height, size = 4624, 2600, 2_000_000
            rows.append(
                {
                    "project_id": project_id,
                    "sha256": key,
                    "original_filename": f"IMG_{index:05d}.jpg",
                    "width": width,
                    "height": height,
                    "size_bytes": size,
                    "mime": "image/jpeg",
                    "site": rng.choice(SITES),
                    "latitude": -27.0 - rng.random(),
                    "longitude": 153.0 + rng.random(),
                    "depth": rng.uniform(1, 10),
                    "taken_at": now,
                    "uploaded_by": user_id,
                    "created_at": now,
                    "labels_version": 0,
                }
            )
        session.execute(insert(Image), rows)
        session.commit()
        ids = [
            row[0]
            for row in session.execute(
                Image.__table__.select()
                .with_only_columns(Image.id)
                .where(Image.project_id == project_id)
                .order_by(Image.id)
            )
        ]
        # 70 % tagged; 10 % with some reviewed cells.
        labels = [
            {"image_id": i, "label": rng.randrange(CLASSES), "set_by": user_id, "set_at": now}
            for i in ids
            if rng.random() < 0.7
        ]
        session.execute(insert(ImageLabel), labels)
        cells = []
        for image_id in ids:
            if rng.random() < 0.1:
                for r in range(ROWS):
                    for c in range(COLS):
                        if rng.random() < 0.6:
                            cells.append(
                                {
                                    "image_id": image_id,
                                    "row": r,
                                    "col": c,
                                    "label": rng.randrange(CLASSES),
                                    "reviewed_by": user_id,
                                    "reviewed_at": now,
                                    "source": "human",
                                    "from_prediction": False,
                                }
                            )
        if cells:  # a tiny project may have no reviewed image
            session.execute(insert(PatchLabel), cells)
        n_predictions = _seed_predictions(session, project_id, ids, rng)
        session.commit()
    engine.dispose()
    return {
        "token": token,
        "project_id": project_id,
        "image_ids": ids,
        "real_ids": ids[:n_files],
        "seed_s": time.perf_counter() - started,
        "labels": len(labels),
        "cells": len(cells),
        "predictions": n_predictions,
    }


def _seed_predictions(session: Any, project_id: int, ids: list[int], rng: random.Random) -> int:
    """Predictions for half the images, when the predictions domain exists."""
    try:
        from sqlalchemy import insert

        from app.db import utcnow
        from app.modelversions.models import ModelVersion
        from app.predictions.models import Prediction
    except ImportError:
        return 0
    version = ModelVersion(project_id=project_id, kind="seafeats", status="active")
    session.add(version)
    session.flush()
    now = utcnow()
    rows = []
    for image_id in ids[::2]:
        probs = np.random.default_rng(image_id).dirichlet(np.ones(CLASSES), size=(ROWS, COLS))
        rows.append(
            {
                "image_id": image_id,
                "model_version_id": version.id,
                "rows": ROWS,
                "cols": COLS,
                "probs": np.round(probs, 4).tolist(),
                "labels": probs.argmax(-1).tolist(),
                "uncertainty": rng.random(),
                "margin": rng.random(),
                "created_at": now,
            }
        )
    session.execute(insert(Prediction), rows)
    return len(rows)


def service_latency(database_url: str, project_id: int, n: int) -> list[dict[str, Any]]:
    """Median / p99 of the list query in-process (no HTTP, no JSON): the DB's share."""
    from app.db import create_db_engine, make_sessionmaker
    from app.images import service
    from app.images.service import ImageFilters
    from app.projects.models import Project

    engine = create_db_engine(database_url)
    out = []
    with make_sessionmaker(engine)() as session:
        project = session.get(Project, project_id)
        assert project is not None
        cases = [
            ("service: list pages (keyset)", ImageFilters(), True),
            ("service: list label=3", ImageFilters(label=3), False),
            ("service: list unlabelled", ImageFilters(unlabelled=True), False),
            ("service: list review=partly", ImageFilters(review="partly"), False),
            ("service: list has_prediction", ImageFilters(has_prediction=True), False),
        ]
        for name, filters, deep in cases:
            times = []
            for i in range(n):
                cursor = str((i * 197) % 9000) if deep else None
                started = time.perf_counter()
                service.list_images(session, project, filters, cursor=cursor, limit=50)
                times.append((time.perf_counter() - started) * 1000)
            out.append({"name": name, "n": n, "p50_ms": round(statistics.median(times), 2),
                        "p99_ms": round(_percentile(times, 99), 2),
                        "max_ms": round(max(times), 2), "avg_bytes": 0})  # fmt: skip
    engine.dispose()
    return out


# --- server --------------------------------------------------------------------


def start_server(
    env: dict[str, str],
    port: int,
    log_path: Path,
    target: str = "app.main:create_app",
    repo: Path = REPO,
) -> subprocess.Popen[bytes]:
    """uvicorn serving ``target`` from the checkout ``repo`` (give it PYTHONPATH too)."""
    log = log_path.open("wb")
    factory = ["--factory"] if target.endswith("create_app") else []
    process = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", target, *factory,
         "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning",
         "--no-access-log"],
        cwd=repo, env=env, stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    return wait_until_healthy(process, port, log_path, 60)


def wait_until_healthy(
    process: subprocess.Popen[bytes], port: int, log_path: Path, seconds: float
) -> subprocess.Popen[bytes]:
    """Wait for a server on ``port`` to answer /healthz; stop it if it never does."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise SystemExit(
                f"server exited early; see {log_path}:\n{log_path.read_text()[-3000:]}"
            )
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                return process
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    process.terminate()
    raise SystemExit(f"server did not answer /healthz within {seconds:.0f} s")


# --- measuring -----------------------------------------------------------------


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def measure(
    client: httpx.Client, name: str, make_url: Callable[[int], str], n: int, warmup: int = 5
) -> dict[str, Any]:
    for i in range(warmup):
        client.get(make_url(i)).raise_for_status()
    times = []
    size = 0
    for i in range(n):
        started = time.perf_counter()
        response = client.get(make_url(i))
        times.append((time.perf_counter() - started) * 1000)
        response.raise_for_status()
        size += len(response.content)
    return {
        "name": name,
        "n": n,
        "p50_ms": round(statistics.median(times), 2),
        "p99_ms": round(_percentile(times, 99), 2),
        "max_ms": round(max(times), 2),
        "avg_bytes": size // n,
    }


def collect_cursors(client: httpx.Client, base: str, pages: int, limit: int) -> list[str | None]:
    """Cursors of the first ``pages`` pages (None = first page), by walking the list."""
    cursors: list[str | None] = [None]
    cursor: str | None = None
    for _ in range(pages - 1):
        params: dict[str, Any] = {"limit": limit}
        if cursor:
            params["cursor"] = cursor
        page = client.get(base, params=params).raise_for_status().json()
        cursor = page["next_cursor"]
        if cursor is None:
            break
        cursors.append(cursor)
    return cursors


def _decode_ms(data: bytes, repeats: int = 5) -> float:
    """What the upload pipeline's full decode of one file costs (JPEG draft at 1/8)."""
    from ml.imageio import load_image

    started = time.perf_counter()
    for _ in range(repeats):
        load_image(data, reduce_to=(256, 256))
    return (time.perf_counter() - started) / repeats * 1000


def raw_write_speed(directory: Path, blobs: list[bytes]) -> float:
    """MB/s of writing and fsyncing each blob to its own new file (plain Python)."""
    directory.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    for index, blob in enumerate(blobs):
        with open(directory / f"raw-{index}.bin", "wb") as handle:
            handle.write(blob)
            handle.flush()
            os.fsync(handle.fileno())
    elapsed = time.perf_counter() - started
    for index in range(len(blobs)):
        (directory / f"raw-{index}.bin").unlink()
    return sum(map(len, blobs)) / MB / elapsed


def raw_direct_write_speed(directory: Path, blobs: list[bytes]) -> float:
    """The same with O_DIRECT (app.storage.directio, as the upload writes): the disk
    without the page cache, whose fresh pages are slow on a VM and make the plain
    figure swing between rounds."""
    directory.mkdir(parents=True, exist_ok=True)
    buffers = AlignedBuffers()
    with buffers.take(max(map(len, blobs))) as buffer:
        started = time.perf_counter()
        for index, blob in enumerate(blobs):
            fd = os.open(directory / f"direct-{index}.bin", os.O_WRONLY | os.O_CREAT, 0o644)
            try:
                write_file(fd, buffer, fill(buffer, [blob]))
                os.fsync(fd)
            finally:
                os.close(fd)
        elapsed = time.perf_counter() - started
    for index in range(len(blobs)):
        (directory / f"direct-{index}.bin").unlink()
    return sum(map(len, blobs)) / MB / elapsed


def process_cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a process, its finished threads included (Linux
    /proc; None elsewhere). The upload's check threads live one request each."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def upload_rounds(
    client: httpx.Client,
    url: str,
    base_jpeg: bytes,
    storage_dir: Path,
    args: argparse.Namespace,
    server_pid: int,
    first_variant: int = 0,
) -> list[dict[str, Any]]:
    """Raw write speed and upload speed, interleaved over several rounds, with the
    CPU time the server and this client spent on each upload. Each round uploads once
    per entry of ``args.in_flight`` (requests kept in flight at once; the first entry
    is the round's headline figure), after one warm-up request that is not counted.

    fsync on ext4 also flushes other files' dirty pages, so each measurement starts
    after ``os.sync()``; every upload sends new content (no duplicates; a caller
    measuring the same server again passes a ``first_variant`` past the last one,
    see ``variants_used``).
    """
    warm = [_variant(base_jpeg, first_variant + i) for i in range(args.per_request)]
    upload_speed(client, url, warm, args.per_request, first_variant, counted=False)
    rounds = []
    next_variant = first_variant + args.per_request
    for round_index in range(args.rounds):
        blobs = [_variant(base_jpeg, next_variant + i) for i in range(args.uploads)]
        os.sync()
        raw = raw_write_speed(storage_dir / ".tmp" / "raw", blobs)
        os.sync()
        direct = raw_direct_write_speed(storage_dir / ".tmp" / "raw", blobs)
        by_mode: dict[int, dict[str, Any]] = {}
        for in_flight in args.in_flight:
            blobs = [_variant(base_jpeg, next_variant + i) for i in range(args.uploads)]
            os.sync()
            by_mode[in_flight] = _measured_upload(
                client, url, blobs, args.per_request, next_variant, in_flight, server_pid
            )
            next_variant += args.uploads
        headline = by_mode[args.in_flight[0]]
        rounds.append(
            {
                "raw_mb_per_s": round(raw, 1),
                "raw_direct_mb_per_s": round(direct, 1),
                **headline,
                "by_in_flight": by_mode,
            }
        )
        figures = "; ".join(
            f"{n} in flight {m['mb_per_s']} MB/s (ratio {m['mb_per_s'] / max(raw, direct):.2f})"
            for n, m in by_mode.items()
        )
        print(
            f"upload round {round_index + 1}: raw {raw:.1f} MB/s, raw O_DIRECT {direct:.1f} "
            f"MB/s; upload {figures}; CPU per MB at {args.in_flight[0]} in flight: server "
            f"{headline.get('server_cpu_ms_per_mb', '?')} ms, client "
            f"{headline['client_cpu_ms_per_mb']} ms ({headline.get('cores_busy', '?')} cores busy)",
            flush=True,
        )
    return rounds


def variants_used(args: argparse.Namespace) -> int:
    """How many distinct files ``upload_rounds`` sends with these arguments."""
    return args.per_request + args.rounds * len(args.in_flight) * args.uploads


def _measured_upload(
    client: httpx.Client,
    url: str,
    blobs: list[bytes],
    per_request: int,
    first: int,
    in_flight: int,
    server_pid: int,
) -> dict[str, Any]:
    server_before, client_before = process_cpu_seconds(server_pid), os.times()
    upload = upload_speed(client, url, blobs, per_request, first, in_flight=in_flight)
    server_after, client_after = process_cpu_seconds(server_pid), os.times()
    client_cpu = sum(client_after[:2]) - sum(client_before[:2])
    upload["client_cpu_ms_per_mb"] = round(client_cpu * 1000 / upload["mb"], 2)
    if server_before is not None and server_after is not None:
        server_cpu = server_after - server_before
        upload["server_cpu_ms_per_mb"] = round(server_cpu * 1000 / upload["mb"], 2)
        upload["cores_busy"] = round((server_cpu + client_cpu) / upload["seconds"], 2)
    return upload


def http_ceiling(
    env: dict[str, str], workdir: Path, base_jpeg: bytes, args: argparse.Namespace
) -> dict[str, float]:
    """MB/s of the same upload requests sent to routes that only read the body, or read
    and SHA-256 it (bench/http_ceiling.py): what any handler on this machine can reach."""
    port = _free_port()
    server = start_server(env, port, workdir / "ceiling.log", "bench.http_ceiling:app")
    blobs = [_variant(base_jpeg, 10**6 + i) for i in range(args.uploads)]
    speeds: dict[str, float] = {}
    try:
        with httpx.Client(timeout=60) as client:
            for route in ("read", "hash", "parse"):
                runs = []
                for _ in range(3):
                    url = f"http://127.0.0.1:{port}/{route}"
                    runs.append(
                        upload_speed(
                            client, url, blobs, args.per_request, counted=False,
                            in_flight=args.in_flight[0],
                        )
                    )  # fmt: skip
                speeds[route] = statistics.median(r["mb_per_s"] for r in runs)
    finally:
        server.terminate()
        server.wait(timeout=30)
    return speeds


def _check_ms(data: bytes, repeats: int = 5) -> float:
    """What the upload pipeline's structural integrity check costs per file."""
    from ml.integrity import inspect_image

    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        inspect_image(data)
        times.append((time.perf_counter() - started) * 1000)
    return statistics.median(times)


def upload_speed(
    client: httpx.Client,
    url: str,
    blobs: list[bytes],
    per_request: int,
    first: int = 0,
    counted: bool = True,
    in_flight: int = 1,
) -> dict[str, Any]:
    """Upload ``blobs`` in requests of ``per_request`` files, ``in_flight`` requests
    at once (each on its own connection, as a browser sends them; 1: one after
    another on ``client``)."""
    requests = [
        [
            ("files", (f"upload_{first + offset + i:05d}.jpg", blob, "image/jpeg"))
            for i, blob in enumerate(blobs[offset : offset + per_request])
        ]
        for offset in range(0, len(blobs), per_request)
    ]

    def send(on: httpx.Client, files: list[Any]) -> int:
        response = on.post(url, files=files, timeout=120)
        response.raise_for_status()
        if not counted:
            return 0
        return sum(1 for f in response.json()["files"] if f["status"] == "stored")

    lanes = [client] + [
        httpx.Client(headers=client.headers, timeout=120) for _ in range(in_flight - 1)
    ]
    try:
        for lane in lanes[1:]:
            lane.get(str(httpx.URL(url).join("/healthz"))).raise_for_status()  # connect
        started = time.perf_counter()
        if in_flight == 1:
            stored = sum(send(client, files) for files in requests)
        else:
            with ThreadPoolExecutor(in_flight) as pool:
                queue = iter(requests)

                def lane_sends(lane: httpx.Client) -> int:
                    return sum(send(lane, files) for files in queue)

                stored = sum(pool.map(lane_sends, lanes))
        elapsed = time.perf_counter() - started
    finally:
        for lane in lanes[1:]:
            lane.close()
    total = sum(map(len, blobs)) / MB
    return {
        "files": len(blobs),
        "stored": stored,
        "mb": round(total, 1),
        "seconds": round(elapsed, 2),
        "mb_per_s": round(total / elapsed, 1),
    }


def run(args: argparse.Namespace) -> dict[str, Any]:
    workdir = Path(tempfile.mkdtemp(prefix="seagrass-bench-", dir=args.workdir))
    database_url = f"sqlite:///{workdir / 'bench.db'}"
    storage_dir = workdir / "files"
    print(f"workdir {workdir}", flush=True)
    seeded = seed(database_url, storage_dir, args.images, args.real_files)
    print(
        f"seeded {args.images} images ({args.real_files} with files), {seeded['labels']} image "
        f"labels, {seeded['cells']} reviewed cells, {seeded['predictions']} predictions "
        f"in {seeded['seed_s']:.1f} s",
        flush=True,
    )
    env = dict(os.environ)
    env.update(
        {
            "SEAGRASS_DATABASE_URL": database_url,
            "SEAGRASS_STORAGE_DIR": str(storage_dir),
            "SEAGRASS_LOG_LEVEL": "WARNING",
            "PYTHONPATH": str(REPO),
        }
    )
    port = _free_port()
    server = start_server(env, port, workdir / "server.log")
    results: dict[str, Any] = {
        "images": args.images,
        "database": "sqlite",
        "cpus": os.cpu_count(),
        "load_before": round(os.getloadavg()[0], 1),
    }
    try:
        api = f"http://127.0.0.1:{port}/api/v1"
        base = f"{api}/projects/{seeded['project_id']}"
        headers = {"Authorization": f"Bearer {seeded['token']}"}
        with httpx.Client(headers=headers, timeout=30) as client:
            images_url = f"{base}/images"
            limit = args.page_size
            cursors = collect_cursors(client, images_url, 40, limit)
            print(f"walked {len(cursors)} pages of {limit}", flush=True)

            def page(i: int, extra: dict[str, str] | None = None) -> str:
                params: dict[str, Any] = {"limit": limit, **(extra or {})}
                cursor = cursors[i % len(cursors)]
                if cursor and not extra:
                    params["cursor"] = cursor
                return str(httpx.URL(images_url, params=params))

            n = args.requests
            lists = [
                measure(client, "list first page", lambda i: page(0), n),
                measure(client, "list pages 1-40 (keyset)", page, n),
                measure(client, "list label=Strappy", lambda i: page(0, {"label": "Strappy"}), n),
                measure(client, "list site=site-07", lambda i: page(0, {"site": "site-07"}), n),
                measure(client, "list unlabelled", lambda i: page(0, {"unlabelled": "true"}), n),
                measure(client, "list review=partly", lambda i: page(0, {"review": "partly"}), n),
                measure(client, "list has_prediction",
                        lambda i: page(0, {"has_prediction": "true"}), n),
            ]  # fmt: skip
            ids = seeded["image_ids"]
            cells = measure(
                client, "get one image's cells",
                lambda i: f"{api}/images/{ids[(i * 7919) % len(ids)]}/cells", n,
            )  # fmt: skip
            direct = service_latency(database_url, seeded["project_id"], n)
            results["latency"] = [*lists, cells, *direct]
            base_jpeg = _photo_jpeg(2 * MB, 1)
            results["decode_ms"] = round(_decode_ms(base_jpeg), 1)
            results["check_ms"] = round(_check_ms(base_jpeg), 1)
            results["upload_rounds"] = upload_rounds(
                client, images_url, base_jpeg, storage_dir, args, server.pid
            )
            results["http_ceiling"] = http_ceiling(env, workdir, base_jpeg, args)
        results["load_after"] = round(os.getloadavg()[0], 1)
    finally:
        server.terminate()
        server.wait(timeout=30)
        if not args.keep:
            shutil.rmtree(workdir, ignore_errors=True)
    return results


def report(results: dict[str, Any]) -> None:
    print()
    print(
        f"API benchmark: {results['images']} images, {results['database']}, loopback; "
        f"{results['cpus']} CPUs, load average {results['load_before']} before, "
        f"{results['load_after']} after (latency tails grow with load)"
    )
    print(f"{'request':34} {'n':>5} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'bytes':>8}")
    for row in results["latency"]:
        print(f"{row['name']:34} {row['n']:5d} {row['p50_ms']:8.2f} {row['p99_ms']:8.2f} "
              f"{row['max_ms']:8.2f} {row['avg_bytes']:8d}")  # fmt: skip
    rounds = results["upload_rounds"]
    raw = statistics.median(r["raw_mb_per_s"] for r in rounds)
    direct = statistics.median(r["raw_direct_mb_per_s"] for r in rounds)
    faster = max(raw, direct)
    modes = list(rounds[0]["by_in_flight"])
    first = rounds[0]
    print(
        f"raw write+fsync of the same files: plain median {raw:.1f} MB/s (runs "
        f"{[r['raw_mb_per_s'] for r in rounds]}); O_DIRECT (the disk without the page "
        f"cache) median {direct:.1f} MB/s (runs {[r['raw_direct_mb_per_s'] for r in rounds]})"
    )
    upload_mb: dict[int, float] = {}
    for mode in modes:
        runs = [r["by_in_flight"][mode] for r in rounds]
        upload_mb[mode] = statistics.median(u["mb_per_s"] for u in runs)
        ratios = [u["mb_per_s"] / max(r["raw_mb_per_s"], r["raw_direct_mb_per_s"])
                  for u, r in zip(runs, rounds, strict=True)]  # fmt: skip
        print(
            f"upload, {_in_flight_words(mode)}: {len(rounds)} rounds of {first['files']} files "
            f"({first['mb']} MB, {sum(u['stored'] for u in runs)} stored in all), median "
            f"{upload_mb[mode]:.1f} MB/s (runs {[u['mb_per_s'] for u in runs]}); / the faster "
            f"raw: median {upload_mb[mode] / faster:.2f}, per round "
            f"{', '.join(f'{x:.2f}' for x in ratios)}; / plain raw {upload_mb[mode] / raw:.2f}"
        )
        if all("server_cpu_ms_per_mb" in u for u in runs):
            per_mb = statistics.median(
                u["server_cpu_ms_per_mb"] + u["client_cpu_ms_per_mb"] for u in runs
            )
            cpus = results["cpus"] or 1
            print(
                f"    CPU: server {statistics.median(u['server_cpu_ms_per_mb'] for u in runs):.2f}"
                f" + client {statistics.median(u['client_cpu_ms_per_mb'] for u in runs):.2f} ms "
                f"per MB (medians), {statistics.median(u['cores_busy'] for u in runs):.2f} of "
                f"{cpus} cores busy; with every core busy that would cap the upload at "
                f"{cpus * 1000 / per_mb:.0f} MB/s"
            )
    headline = upload_mb[modes[0]]
    ceiling = results["http_ceiling"]
    print(
        f"HTTP ceiling on this machine (same requests, {_in_flight_words(modes[0])}, bare "
        f"routes): reading the body {ceiling['read']:.1f} MB/s, reading and SHA-256 "
        f"{ceiling['hash']:.1f} MB/s, receiving and parsing as the upload does, files "
        f"dropped, {ceiling['parse']:.1f} MB/s ({ceiling['parse'] / faster:.2f} x the faster "
        f"raw); the upload reaches {headline / ceiling['parse']:.2f} of the last"
    )
    worst = max(r["p99_ms"] for r in results["latency"] if r["name"].startswith("list"))
    print(
        f"per 2 MB file: structural integrity check {results['check_ms']} ms "
        f"(a full decode, draft 1/8, would be {results['decode_ms']} ms)"
    )
    print(f"target list p99 < 50 ms: {'met' if worst < 50 else 'NOT met'} (worst {worst} ms)")
    # Judged against the faster of the two baselines (the disk can do that much), for
    # the upload sent as the web UI sends it, then for each other way measured.
    for index, mode in enumerate(modes):
        ratio = upload_mb[mode] / faster
        what = "target upload >= 0.5 x raw (the faster baseline)" if index == 0 else "    the same"
        print(
            f"{what}, {_in_flight_words(mode)}: {'met' if ratio >= 0.5 else 'NOT met'} "
            f"({ratio:.2f}; against plain raw alone {upload_mb[mode] / raw:.2f})"
        )


def _in_flight_words(in_flight: int) -> str:
    if in_flight == 1:
        return "one request at a time"
    ui = " as the web UI sends them" if in_flight == WEB_UI_IN_FLIGHT else ""
    return f"{in_flight} requests in flight{ui}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=int, default=10_000)
    parser.add_argument("--real-files", type=int, default=50)
    parser.add_argument("--requests", type=int, default=300, help="requests per measurement")
    parser.add_argument("--page-size", type=int, default=50)
    parser.add_argument("--uploads", type=int, default=200)
    parser.add_argument("--per-request", type=int, default=10, help="files per upload request")
    parser.add_argument(
        "--in-flight", type=int, nargs="+", default=[WEB_UI_IN_FLIGHT, 1],
        help="requests kept in flight at once, one upload per value and round; the first "
        "is judged against the target (default: as the web UI uploads, then one at a time)",
    )  # fmt: skip
    parser.add_argument("--rounds", type=int, default=5, help="interleaved raw/upload rounds")
    parser.add_argument("--workdir", default=None, help="parent folder of the temp dir")
    parser.add_argument("--json", action="store_true", help="also print the results as JSON")
    parser.add_argument("--keep", action="store_true", help="keep the temp DB and files")
    args = parser.parse_args()
    if len(set(args.in_flight)) != len(args.in_flight) or min(args.in_flight) < 1:
        parser.error("--in-flight takes distinct values of at least 1")
    results = run(args)
    report(results)
    if args.json:
        print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
