"""Soak: a bounded mixed load on loopback against a real ``seagrass serve``.

Run ``.venv/bin/python bench/soak.py`` (``--duration 120`` seconds of load by default,
then ``--settle 60`` seconds of quiet). It seeds a temporary SQLite database (the
serving benchmark's user and project with untrained SeaFeats and SeaCLIP bundles
active, and ``--viewers`` viewer accounts), starts ``seagrass serve`` on a free port
with its embedded worker, warms it up (one prediction loads the models), then at once:

* holds ``--streams`` job event streams open, spread over the viewers (and checks that
  one stream past a viewer's cap is refused with 429);
* lists the project's images in a loop (the figure to watch while the streams are open),
  from a process of its own, as a person's browser would: the load client's event
  loop is busy with the streams and uploads, and a listing timed there would include
  that loop's lateness (printed too);
* uploads batches of small JPEGs, and every few batches a PNG of ~0.5 MB that declares
  12000 x 12000 px (with a byte after its end, so the upload check must decode it);
* asks for thumbnails of what was uploaded (the derivative path decodes the large PNGs);
* sends synchronous predictions (small JPEGs, now and then the large PNG);
* saves patch cells (read the version, write a cell);
* holds trickling uploads open (``trickles``): each of ``TRICKLERS`` annotator accounts
  keeps its cap of uploads sending a large Content-Length and then a byte a second,
  reopening each one the server cuts off (408), and one more per account must be
  refused (429).
* sends hostile job requests (``large-params``): a body past the jobs route's limit,
  parameters with an unknown key, and the most image ids a job takes, none of the
  project's; each must be refused (413, 422, 404), and the job list stay small.

It prints requests by route and status, p50/p99 per route, the server's resident
memory (summed over its processes) before the load, its peak, and 60 s after the load,
and the CPU model. Targets: no 5xx, image-list p99 under 100 ms while the streams are
open, RSS after at most 1.2x before, and the server still running. The client runs on
the same machine and takes CPU from the server: figures from a 2-core machine are
pessimistic. ``--client-niceness 19`` runs the load (not the probe) at the lowest
priority, the nearest a 2-core machine comes to a load from other machines; compare the
request counts it prints with a run without it, to see that the same load arrived.
Not a test: nothing asserts.

``--production`` runs the same load against the production process set instead of
SQLite and the embedded worker: a PostgreSQL cluster and a Redis server of its own
(``initdb``/``pg_ctl`` and ``redis-server`` must be installed), ``seagrass serve`` with
``--api-processes`` (2) processes on one port, and a separate ``seagrass worker``. The
per-user caps (event streams, uploads in progress) are counted per API process, so
there a client may get past one process's cap by landing on the other.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import multiprocessing
import os
import random
import signal
import statistics
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import httpx
from PIL import Image

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from bench.serve import free_port, prepare, wait_until_serving  # noqa: E402
from ml.device import cpu_model  # noqa: E402
from tests.support.production import (  # noqa: E402
    PostgresCluster,
    Production,
    RedisServer,
    children,
    missing_servers,
)

PASSWORD = "soak password 1"
BIG_SIDE = 12_000
STREAMS_PER_VIEWER = 10
LISTING_WINDOW_S = 30
# Annotator accounts sending trickling uploads, each holding as many as it may
# (the default SEAGRASS_UPLOADS_PER_USER), so that other uploads still find room.
TRICKLERS = 2
TRICKLES_PER_USER = 4
TRICKLE_DECLARED_BYTES = 100 * 1024 * 1024


# ------------------------------------------------------------------ inputs


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def big_png(side: int) -> bytes:
    """A flat RGB PNG of side x side px, compressed row by row (never held decoded)."""
    compressor = zlib.compressobj(9)
    row = b"\x00" + bytes([20, 110, 70]) * side
    idat = bytearray()
    for _ in range(side):
        idat += compressor.compress(row)
    idat += compressor.flush()
    ihdr = struct.pack(">IIBBBBB", side, side, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + _chunk(b"IHDR", ihdr)
        + _chunk(b"IDAT", bytes(idat))
        + _chunk(b"IEND", b"")
    )


def small_jpeg(rng: random.Random) -> bytes:
    image = Image.effect_noise((320, 240), 40).convert("RGB")
    image.paste((rng.randrange(256), rng.randrange(256), rng.randrange(256)), (0, 0, 40, 40))
    out = io.BytesIO()
    image.save(out, format="JPEG", quality=85)
    return out.getvalue()


class JpegPool:
    """Distinct small JPEGs made before the load starts, so encoding them does not
    take the load client's CPU (and delay its requests) while it measures."""

    def __init__(self, rng: random.Random, count: int) -> None:
        self._photos = [small_jpeg(rng) for _ in range(count)]
        self._next = 0

    def take(self) -> bytes:
        photo = self._photos[self._next % len(self._photos)]
        self._next += 1
        return photo


# ------------------------------------------------------------------ server


def _env(root: Path, port: int) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SEAGRASS_")}
    env.update(
        SEAGRASS_DATABASE_URL=f"sqlite:///{root / 'seagrass.db'}",
        SEAGRASS_STORAGE_DIR=str(root / "files"),
        SEAGRASS_BROKER_DIR=str(root / "broker"),
        SEAGRASS_SECRET_KEY="soak",
        SEAGRASS_LOG_LEVEL="WARNING",
        SEAGRASS_PORT=str(port),
        SEAGRASS_PREDICT_RATE_PER_MINUTE="0",
        SEAGRASS_PREDICT_PATCH_SIZE="0",
        SEAGRASS_EVENT_STREAMS_PER_USER=str(STREAMS_PER_VIEWER),
        SEAGRASS_FRONTEND_DIR=str(root / "no-frontend"),
        SEAGRASS_WORKER_TORCH_THREADS="1",
        SEAGRASS_API_TORCH_THREADS="1",
        OMP_NUM_THREADS="1",
        PYTHONPATH=str(REPO_ROOT),
    )
    return env


def seed(root: Path, env: dict[str, str], viewers: int, patch_size: int) -> dict[str, Any]:
    """Database rows made before the server starts (so it creates no first admin): the
    serving benchmark's user, project and two active versions, plus viewer accounts."""
    os.environ.update({k: v for k, v in env.items() if k.startswith("SEAGRASS_")})
    from app.auth import service as auth_service
    from app.auth.models import Membership
    from app.db import create_db_engine, make_sessionmaker

    token, project_id, _ = prepare(root, patch_size, env["SEAGRASS_DATABASE_URL"])
    engine = create_db_engine(env["SEAGRASS_DATABASE_URL"])
    emails = [f"viewer{n:03d}@example.org" for n in range(viewers)]
    trickler_tokens = []
    with make_sessionmaker(engine)() as session:
        for email in emails:
            user = auth_service.create_user(session, email, PASSWORD)
            session.add(Membership(project_id=project_id, user_id=user.id, role="viewer"))
        for n in range(TRICKLERS):
            user = auth_service.create_user(session, f"trickler{n}@example.org", PASSWORD)
            session.add(Membership(project_id=project_id, user_id=user.id, role="annotator"))
            trickler_tokens.append(auth_service.create_api_token(session, user, "soak")[1])
        session.commit()
    engine.dispose()
    return {
        "token": token,
        "project_id": project_id,
        "viewers": emails,
        "trickler_tokens": trickler_tokens,
    }


def start_serve(root: Path, env: dict[str, str], port: int) -> subprocess.Popen[bytes]:
    seagrass = Path(sys.executable).with_name("seagrass")
    argv = [str(seagrass), "serve", "--host", "127.0.0.1", "--port", str(port)]
    with (root / "server.log").open("wb") as log:
        process = subprocess.Popen(
            argv, env=env, cwd=root, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )
    return wait_until_serving(process, port, root / "server.log")


# A process's depth under `seagrass serve` -> what it is.
ROLES = ("API", "worker", "worker child")
# With --production: serve's supervisor and its API processes; the worker and its pool.
API_ROLES = ("API supervisor", "API")
WORKER_ROLES = ("worker", "worker child")
# A process to measure with everything under it, and the role at each depth.
Tree = tuple[int, tuple[str, ...]]


def memory_kib(trees: list[Tree]) -> dict[str, int]:
    """Resident memory in KiB of each tree's process and every process under it (the
    embedded worker and its children, or the API processes): VmRSS summed, how many
    processes, and VmRSS by role."""
    found = {"VmRSS": 0, "processes": 0}
    for pid, roles in trees:
        found.update({role: found.get(role, 0) for role in roles})
        _add_tree(found, pid, roles)
    return found


def _add_tree(found: dict[str, int], pid: int, roles: tuple[str, ...]) -> None:
    pending = [(pid, 0)]
    while pending:
        current, depth = pending.pop()
        try:
            status = Path(f"/proc/{current}/status").read_text()
        except OSError:
            continue  # ended meanwhile
        for line in status.splitlines():
            key, _, rest = line.partition(":")
            if key == "VmRSS":
                found["VmRSS"] += int(rest.split()[0])
                found[roles[min(depth, len(roles) - 1)]] += int(rest.split()[0])
        found["processes"] += 1
        pending.extend((child, depth + 1) for child in children(current))


# ------------------------------------------------------------------ load


class Stats:
    def __init__(self) -> None:
        self.latencies: dict[str, list[float]] = defaultdict(list)
        self.statuses: dict[str, Counter[int]] = defaultdict(Counter)
        self.outcomes: Counter[str] = Counter()
        # Image-list latencies by LISTING_WINDOW_S of load: does the wait grow as the
        # project fills up?
        self.listing_windows: dict[int, list[float]] = defaultdict(list)

    async def call(self, route: str, send: Any) -> httpx.Response | None:
        started = time.perf_counter()
        try:
            response: httpx.Response = await send
        except httpx.HTTPError as exc:
            self.statuses[route][-1] += 1
            self.outcomes[f"{route}: {type(exc).__name__}"] += 1
            return None
        self.latencies[route].append(time.perf_counter() - started)
        self.statuses[route][response.status_code] += 1
        return response


def _pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, max(0, round(q * len(ordered)) - 1))]


async def hold_streams(
    base: str, pid: int, viewers: list[str], count: int, stats: Stats, stop: asyncio.Event
) -> dict[str, int]:
    """Open ``count`` event streams (STREAMS_PER_VIEWER per viewer) and keep reading
    them until ``stop``; one more for the first viewer must be refused (429)."""
    limits = httpx.Limits(max_connections=STREAMS_PER_VIEWER + 2, max_keepalive_connections=0)
    clients: list[httpx.AsyncClient] = []
    for email in viewers[: -(-count // STREAMS_PER_VIEWER)]:
        client = httpx.AsyncClient(base_url=base, timeout=60, limits=limits)
        login = await client.post("/api/v1/auth/login", json={"email": email, "password": PASSWORD})
        login.raise_for_status()
        clients.append(client)
    url = f"/api/v1/projects/{pid}/jobs/events?timeout=3600"
    opened = {"open": 0, "refused_past_cap": 0, "bytes": 0}
    responses: list[httpx.Response] = []

    async def read(response: httpx.Response) -> None:
        async for chunk in response.aiter_raw():
            opened["bytes"] += len(chunk)

    readers = []
    for n in range(count):
        client = clients[n // STREAMS_PER_VIEWER]
        response = await stats.call(
            "GET events (open)", client.send(client.build_request("GET", url), stream=True)
        )
        if response is not None and response.status_code == 200:
            opened["open"] += 1
            responses.append(response)
            readers.append(asyncio.create_task(read(response)))
    # Streamed and closed at once: with several API processes (--production) it may
    # land on one where this viewer is under the cap, and then it is a stream too.
    extra = await clients[0].send(clients[0].build_request("GET", url), stream=True)
    opened["refused_past_cap"] = int(extra.status_code == 429)
    await extra.aclose()
    await stop.wait()
    for task in readers:
        task.cancel()
    for response in responses:
        await response.aclose()
    for client in clients:
        await client.aclose()
    return opened


async def _trickle_once(base: str, path: str, token: str, stop: asyncio.Event) -> int:
    """One upload that declares TRICKLE_DECLARED_BYTES and sends a byte a second until
    the server answers (its status) or ``stop`` (-2: still open)."""
    parts = base.removeprefix("http://").split(":")
    reader, writer = await asyncio.open_connection(parts[0], int(parts[1]))
    boundary = "soak-trickle"
    head = (
        f"POST {path} HTTP/1.1\r\nHost: {parts[0]}\r\nAuthorization: Bearer {token}\r\n"
        f"Content-Type: multipart/form-data; boundary={boundary}\r\n"
        f"Content-Length: {TRICKLE_DECLARED_BYTES}\r\n\r\n"
        f'--{boundary}\r\nContent-Disposition: form-data; name="files"; '
        'filename="slow.jpg"\r\nContent-Type: image/jpeg\r\n\r\n\xff\xd8\xff'
    )
    status = -2
    try:
        writer.write(head.encode("latin-1"))
        await writer.drain()
        answer = asyncio.ensure_future(reader.readline())
        while not stop.is_set():
            done, _ = await asyncio.wait({answer}, timeout=1.0)
            if done:
                line = answer.result()
                status = int(line.split()[1]) if line.startswith(b"HTTP/") else -1
                break
            writer.write(b"\x00")
            await writer.drain()
        answer.cancel()
    except (ConnectionError, OSError):
        status = -1
    finally:
        writer.close()
    return status


async def trickling_uploads(
    base: str, pid: int, tokens: list[str], deadline: float, stats: Stats
) -> None:
    """TRICKLES_PER_USER trickling uploads per token, each reopened when the server
    answers it (408 once it falls under the minimum rate), until ``deadline``; then
    one more per token, which must be refused (429) while the others are open."""
    stop = asyncio.Event()
    route = "POST upload (trickle)"
    path = f"/api/v1/projects/{pid}/images"

    async def lane(token: str) -> None:
        while not stop.is_set():
            started = time.perf_counter()
            status = await _trickle_once(base, path, token, stop)
            if status != -2:
                stats.statuses[route][status] += 1
                stats.latencies[route].append(time.perf_counter() - started)
            if status in (-1, 429, 503):
                await asyncio.sleep(1.0)  # refused or cut: do not spin

    lanes = [asyncio.create_task(lane(t)) for t in tokens for _ in range(TRICKLES_PER_USER)]
    await asyncio.sleep(5)  # let every lane's upload start before the extra one
    async with httpx.AsyncClient(base_url=base, timeout=30) as client:
        for token in tokens:
            extra = await stats.call(
                "POST upload (past the cap)",
                client.post(
                    path,
                    files=[("files", ("extra.jpg", b"\xff\xd8\xff", "image/jpeg"))],
                    headers={"Authorization": f"Bearer {token}"},
                ),
            )
            if extra is not None:
                stats.outcomes[f"upload past a trickler's cap: {extra.status_code}"] += 1
    await asyncio.sleep(max(0.0, deadline - time.monotonic()))
    stop.set()
    await asyncio.gather(*lanes)


LOADS = ("uploads", "big", "thumbnails", "predicts", "cells", "trickles", "large-params")

# The large-parameter load's bodies: past the jobs route's body limit, within it but
# with an unknown key, and 100 000 image ids (the most a job takes) of no image.
LARGE_BODY_BYTES = 2 * 1024 * 1024
IN_LIMIT_BYTES = 500 * 1024
MOST_IMAGE_IDS = 100_000
# What a job list may weigh after the load: every job is summarised.
JOB_LIST_TARGET_BYTES = 1024 * 1024


def large_param_bodies() -> list[tuple[str, int, bytes]]:
    """(route, the status that refuses it, JSON body) of each hostile job request."""

    def export(options: dict[str, str]) -> bytes:
        return json.dumps(
            {"kind": "export", "params": {"format": "cells", "options": options}}
        ).encode()

    ids = [2**31 - 1 - i for i in range(MOST_IMAGE_IDS)]
    return [
        ("POST job (body past the limit)", 413, export({"x": "y" * LARGE_BODY_BYTES})),
        ("POST job (unknown key)", 422, export({"x": "y" * IN_LIMIT_BYTES})),
        (
            "POST job (100k foreign image ids)",
            404,
            json.dumps({"kind": "pretrain_simclr", "params": {"image_ids": ids}}).encode(),
        ),
    ]


async def large_params(client: httpx.AsyncClient, pid: int, deadline: float, stats: Stats) -> None:
    """Hostile job requests every 0.5 s; then weigh the project's job list."""
    bodies = large_param_bodies()
    n = 0
    while time.monotonic() < deadline:
        route, refused, body = bodies[n % len(bodies)]
        response = await stats.call(
            route,
            client.post(
                f"/api/v1/projects/{pid}/jobs",
                content=body,
                headers={"Content-Type": "application/json"},
            ),
        )
        if response is not None and response.status_code != refused:
            stats.outcomes[f"{route}: answered {response.status_code}, not {refused}"] += 1
        n += 1
        await asyncio.sleep(0.5)
    listing = await stats.call("GET jobs", client.get(f"/api/v1/projects/{pid}/jobs"))
    if listing is not None:
        under = len(listing.content) <= JOB_LIST_TARGET_BYTES
        stats.outcomes[
            f"job list after the load: {len(listing.content):,} bytes "
            f"({'within' if under else 'past'} the {JOB_LIST_TARGET_BYTES:,} target)"
        ] += 1


async def run_load(
    base: str,
    token: str,
    pid: int,
    duration: float,
    stats: Stats,
    big: bytes,
    without: frozenset[str] = frozenset(),
    client_niceness: int = 0,
    trickler_tokens: list[str] | None = None,
) -> None:
    rng = random.Random(7)
    auth = {"Authorization": f"Bearer {token}"}
    client = httpx.AsyncClient(
        base_url=base, headers=auth, timeout=120, limits=httpx.Limits(max_connections=32)
    )
    deadline = time.monotonic() + duration
    images: list[int] = []
    big_count = 0

    # Uploads every 0.5 s (4 each) and predictions every 0.3 s, with room to spare.
    jpegs = JpegPool(rng, int(duration * 12) + 50)

    async def uploads() -> None:
        nonlocal big_count
        batch = 0
        while time.monotonic() < deadline:
            files = [("files", (f"s{batch}-{i}.jpg", jpegs.take(), "image/jpeg")) for i in range(4)]
            if batch % 4 == 3 and "big" not in without:
                big_count += 1
                # Byte-distinct, and a byte after the end: the check must decode it.
                files.append(
                    (
                        "files",
                        (
                            f"big{batch}.png",
                            big + bytes([0, big_count % 256, batch % 256]),
                            "image/png",
                        ),
                    )
                )
            response = await stats.call(
                "POST upload", client.post(f"/api/v1/projects/{pid}/images", files=files)
            )
            if response is not None and response.status_code == 200:
                for outcome in response.json()["files"]:
                    stats.outcomes[f"upload file {outcome['status']}"] += 1
                    if outcome.get("image_id"):
                        images.append(outcome["image_id"])
            batch += 1
            await asyncio.sleep(0.5)

    async def thumbnails() -> None:
        while time.monotonic() < deadline:
            if images:
                image_id = rng.choice(images[-20:])
                await stats.call(
                    "GET thumbnail", client.get(f"/api/v1/images/{image_id}/thumbnail")
                )
            await asyncio.sleep(0.2)

    async def predicts() -> None:
        n = 0
        while time.monotonic() < deadline:
            with_big = n % 8 == 7 and "big" not in without
            data, kind = (big, "image/png") if with_big else (jpegs.take(), "image/jpeg")
            route = "POST predict (big PNG)" if kind == "image/png" else "POST predict"
            await stats.call(
                route,
                client.post(
                    "/api/v1/predict",
                    params={"project_id": pid},
                    content=data,
                    headers={"Content-Type": kind},
                ),
            )
            n += 1
            await asyncio.sleep(0.3)

    async def cell_saves() -> None:
        while time.monotonic() < deadline:
            if images:
                image_id = rng.choice(images)
                state = await stats.call(
                    "GET cells", client.get(f"/api/v1/images/{image_id}/cells")
                )
                if state is not None and state.status_code == 200:
                    body = {
                        "base_version": state.json()["version"],
                        "cells": [
                            {
                                "row": rng.randrange(5),
                                "col": rng.randrange(8),
                                "label": rng.randrange(4),
                            }
                        ],
                    }
                    await stats.call(
                        "PUT cells", client.put(f"/api/v1/images/{image_id}/cells", json=body)
                    )
            await asyncio.sleep(0.1)

    loads = {
        "uploads": uploads,
        "thumbnails": thumbnails,
        "predicts": predicts,
        "cells": cell_saves,
        "trickles": lambda: trickling_uploads(base, pid, trickler_tokens or [], deadline, stats),
        "large-params": lambda: large_params(client, pid, deadline, stats),
    }
    probe = ListingProbe(base, token, pid, duration)
    probe.start()
    if client_niceness:
        # After the probe started, so only the load drops: the probe is the person whose
        # wait is measured, the load stands for other people's machines.
        os.nice(client_niceness)
    await asyncio.gather(
        probe.collect(stats),
        watch_loop_lag(stats, deadline),
        *(run() for name, run in loads.items() if name not in without),
    )
    await client.aclose()


async def watch_loop_lag(stats: Stats, deadline: float) -> None:
    """How late the load client's own event loop wakes up: what its busy loop would
    add to any latency it timed itself."""
    while time.monotonic() < deadline:
        asked = time.perf_counter()
        await asyncio.sleep(0.05)
        stats.latencies["(load client loop lag)"].append(time.perf_counter() - asked - 0.05)


async def _list_images(
    base: str, token: str, pid: int, duration: float
) -> list[tuple[int, float, float]]:
    """(status, seconds, seconds into the load) of each listing; status -1 for a
    connection error."""
    timed: list[tuple[int, float, float]] = []
    async with httpx.AsyncClient(
        base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=120
    ) as client:
        begun = time.perf_counter()
        deadline = time.monotonic() + duration
        while time.monotonic() < deadline:
            started = time.perf_counter()
            try:
                response = await client.get(f"/api/v1/projects/{pid}/images", params={"limit": 100})
                status = response.status_code
            except httpx.HTTPError:
                status = -1
            timed.append((status, time.perf_counter() - started, started - begun))
            await asyncio.sleep(0.05)
    return timed


def _probe_main(base: str, token: str, pid: int, duration: float, conn: Any) -> None:
    conn.send(asyncio.run(_list_images(base, token, pid, duration)))
    conn.close()


class ListingProbe:
    """Lists the project's images every 50 ms from a process of its own, as a person's
    browser would: the load client's 500 streams and uploads share one event loop,
    and a listing timed there would include the time that loop was busy."""

    def __init__(self, base: str, token: str, pid: int, duration: float) -> None:
        context = multiprocessing.get_context("spawn")
        self.ours, self._theirs = context.Pipe(duplex=False)
        self.process = context.Process(
            target=_probe_main, args=(base, token, pid, duration, self._theirs), daemon=True
        )

    def start(self) -> None:
        """Start listing, at the priority the calling process has now."""
        self.process.start()
        self._theirs.close()

    async def collect(self, stats: Stats) -> None:
        timed: list[tuple[int, float, float]] = await asyncio.to_thread(self.ours.recv)
        self.process.join()
        for status, seconds, into in timed:
            stats.statuses["GET images"][status] += 1
            if status > 0:
                stats.latencies["GET images"].append(seconds)
                stats.listing_windows[int(into // LISTING_WINDOW_S)].append(seconds)


async def wait_for_jobs(client: httpx.AsyncClient, pid: int, timeout_s: float) -> None:
    """Wait until the project has jobs and none is queued or running."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        jobs = (await client.get(f"/api/v1/projects/{pid}/jobs")).json()["items"]
        if jobs and all(job["state"] not in ("queued", "running") for job in jobs):
            return
        await asyncio.sleep(0.5)
    print(f"warning: the warm-up's jobs did not finish in {timeout_s:.0f} s", file=sys.stderr)


async def soak(
    args: argparse.Namespace, base: str, seeded: dict[str, Any], trees: list[Tree]
) -> dict[str, Any]:
    stats = Stats()
    big = big_png(BIG_SIDE)
    pid, token = seeded["project_id"], seeded["token"]
    async with httpx.AsyncClient(
        base_url=base, headers={"Authorization": f"Bearer {token}"}, timeout=120
    ) as warm:
        # Load the models and make one derivative, so 'before' includes what stays cached.
        rng = random.Random(1)
        await warm.post(
            "/api/v1/predict",
            params={"project_id": pid},
            content=small_jpeg(rng),
            headers={"Content-Type": "image/jpeg"},
        )
        up = await warm.post(
            f"/api/v1/projects/{pid}/images",
            files=[("files", ("warm.jpg", small_jpeg(rng), "image/jpeg"))],
        )
        image_id = up.json()["files"][0]["image_id"]
        await warm.get(f"/api/v1/images/{image_id}/thumbnail")
        await warm.get(f"/api/v1/projects/{pid}/images")
        # The upload queued predictions: once the worker ran them, it holds its models
        # too, and what it keeps cached is not counted as memory the load left behind.
        await wait_for_jobs(warm, pid, timeout_s=300)
    await asyncio.sleep(5)
    before = memory_kib(trees)
    stop = asyncio.Event()
    streams_task = asyncio.create_task(
        hold_streams(base, pid, seeded["viewers"], args.streams, stats, stop)
    )
    # Let the streams open before the load starts (their opening is timed too).
    while (
        len(stats.latencies["GET events (open)"])
        + sum(stats.statuses["GET events (open)"].values())
        < args.streams
        and not streams_task.done()
    ):
        await asyncio.sleep(0.2)
    peak_rss = 0

    async def sample() -> None:
        nonlocal peak_rss
        while not stop.is_set():
            peak_rss = max(peak_rss, memory_kib(trees)["VmRSS"])
            await asyncio.sleep(0.5)

    sampler = asyncio.create_task(sample())
    started = time.monotonic()
    await run_load(
        base,
        token,
        pid,
        args.duration,
        stats,
        big,
        args.without,
        args.client_niceness,
        seeded["trickler_tokens"],
    )
    load_s = time.monotonic() - started
    stop.set()
    streams = await streams_task
    await sampler
    await asyncio.sleep(args.settle)
    after = memory_kib(trees)
    return {
        "stats": stats,
        "streams": streams,
        "before": before,
        "after": after,
        "peak_sampled": peak_rss,
        "load_s": load_s,
    }


def report(result: dict[str, Any], args: argparse.Namespace, alive: bool) -> None:
    stats: Stats = result["stats"]
    print(
        f"CPU: {cpu_model()} ({os.cpu_count()} logical CPUs, shared with the load client, "
        f"which ran at niceness {args.client_niceness})"
    )
    print(
        f"load {result['load_s']:.0f} s, then {args.settle:.0f} s quiet; "
        f"streams: {result['streams']}"
    )
    if args.without:
        print(f"left out: {', '.join(sorted(args.without))} (not the full soak)")
    print(f"{'route':26s} {'n':>6s} {'p50 ms':>9s} {'p99 ms':>9s}  statuses")
    errors_5xx = 0
    for route in sorted(stats.statuses):
        counts = stats.statuses[route]
        errors_5xx += sum(v for k, v in counts.items() if k >= 500)
        lat = stats.latencies.get(route, [])
        p50 = statistics.median(lat) * 1000 if lat else float("nan")
        p99 = _pct(lat, 0.99) * 1000 if lat else float("nan")
        codes = ", ".join(
            f"{k if k >= 0 else 'conn-error'}: {v}" for k, v in sorted(counts.items())
        )
        print(f"{route:26s} {sum(counts.values()):6d} {p50:9.1f} {p99:9.1f}  {codes}")
    for what, n in sorted(stats.outcomes.items()):
        print(f"  {what}: {n}")
    before, after = result["before"]["VmRSS"], result["after"]["VmRSS"]
    peak = max(result["after"]["VmRSS"], result["peak_sampled"])
    which = (
        f"{args.api_processes} API processes and a separate worker"
        if args.production
        else "API and embedded worker"
    )
    print(
        f"server RSS ({result['after']['processes']} processes: {which}) "
        f"before {before / 1024:.0f} MiB, peak {peak / 1024:.0f} MiB, "
        f"{args.settle:.0f} s after {after / 1024:.0f} MiB "
        f"(after/before {after / before:.2f}, target <= 1.2)"
    )
    print(
        "  by process, before -> after (MiB): "
        + ", ".join(
            f"{role} {result['before'][role] / 1024:.0f} -> {result['after'][role] / 1024:.0f}"
            for role in result["before"]
            if role not in ("VmRSS", "processes")
        )
    )
    lag = stats.latencies.get("(load client loop lag)", [])
    if lag:
        print(
            f"load client's event loop late by p50 {statistics.median(lag) * 1000:.1f} / "
            f"p99 {_pct(lag, 0.99) * 1000:.1f} ms (in its own figures, not the listing's)"
        )
    image_lat = stats.latencies.get("GET images", [])
    if image_lat:
        print(
            f"image-list p99 with streams open: {_pct(image_lat, 0.99) * 1000:.1f} ms "
            "(target < 100)"
        )
        windows = ", ".join(
            f"{n * LISTING_WINDOW_S}-{(n + 1) * LISTING_WINDOW_S} s: "
            f"{_pct(values, 0.99) * 1000:.0f}"
            for n, values in sorted(stats.listing_windows.items())
        )
        print(f"  p99 ms by {LISTING_WINDOW_S} s of load: {windows}")
    print(f"5xx responses: {errors_5xx} (target 0); server still running: {alive}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=120.0, help="seconds of mixed load")
    parser.add_argument("--settle", type=float, default=60.0, help="quiet seconds before 'after'")
    parser.add_argument("--streams", type=int, default=500)
    parser.add_argument("--viewers", type=int, default=0, help="default: streams / 10 + 1")
    parser.add_argument("--patch-size", type=int, default=32)
    parser.add_argument(
        "--client-niceness",
        type=int,
        default=0,
        choices=range(20),
        metavar="0-19",
        help="run the load (not the listing probe) this much nicer, so that on a small "
        "machine the load client takes less CPU from the server it measures",
    )
    parser.add_argument(
        "--without",
        default="",
        help=f"comma-separated loads to leave out, to find what slows a route: {', '.join(LOADS)}",
    )
    parser.add_argument(
        "--production",
        action="store_true",
        help="run against PostgreSQL, Redis, a separate worker and several API processes "
        "(servers of its own) instead of SQLite and the embedded worker",
    )
    parser.add_argument(
        "--api-processes", type=int, default=2, help="API processes with --production"
    )
    args = parser.parse_args()
    args.without = frozenset(name for name in args.without.split(",") if name)
    if args.without - set(LOADS):
        parser.error(f"--without: unknown {sorted(args.without - set(LOADS))}; known {LOADS}")
    viewers = args.viewers or args.streams // STREAMS_PER_VIEWER + 1
    with tempfile.TemporaryDirectory(prefix="seagrass-soak-") as tmp:
        root = Path(tmp)
        port = free_port()
        env = _env(root, port)
        if args.production:
            return _soak_production(args, root, env, port, viewers)
        seeded = seed(root, env, viewers, args.patch_size)
        server = start_serve(root, env, port)
        try:
            result = asyncio.run(
                soak(args, f"http://127.0.0.1:{port}", seeded, [(server.pid, ROLES)])
            )
            alive = server.poll() is None
        finally:
            os.killpg(server.pid, signal.SIGINT)
            try:
                server.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(server.pid, signal.SIGKILL)
        report(result, args, alive)
        _tracebacks(root / "server.log")
    return 0


def _tracebacks(*logs: Path) -> None:
    for log in logs:
        text = log.read_text(errors="replace") if log.exists() else ""
        if "Traceback" in text:
            print(f"{log.name} has tracebacks; last lines:\n" + text[-2000:])


def _soak_production(
    args: argparse.Namespace, root: Path, env: dict[str, str], port: int, viewers: int
) -> int:
    """The same load against the production process set: a PostgreSQL cluster and a
    Redis server of its own, ``seagrass serve`` with ``--api-processes`` processes on
    one port, and a separate ``seagrass worker`` (tests/support/production.py)."""
    reason = missing_servers()
    if reason:
        raise SystemExit(f"--production: {reason}")
    cluster = PostgresCluster()
    redis = RedisServer(root / "redis")
    production: Production | None = None
    try:
        cluster.start()
        redis.start()
        env = {
            **env,
            "SEAGRASS_DATABASE_URL": cluster.create_database("soak"),
            "SEAGRASS_BROKER_URL": redis.url(0),
            "SEAGRASS_EMBEDDED_WORKER": "never",
            "SEAGRASS_API_PROCESSES": str(args.api_processes),
        }
        seeded = seed(root, env, viewers, args.patch_size)
        overrides = {k: v for k, v in env.items() if k.startswith("SEAGRASS_")}
        production = Production(
            root,
            env["SEAGRASS_DATABASE_URL"],
            redis.url(0),
            api_processes=args.api_processes,
            extra_env=overrides,
            port=port,
        )
        api = production.start_api(timeout_s=300)
        worker = production.start_worker(timeout_s=300)
        trees: list[Tree] = [(api.process.pid, API_ROLES), (worker.process.pid, WORKER_ROLES)]
        result = asyncio.run(soak(args, production.base, seeded, trees))
        alive = api.alive() and worker.alive()
    finally:
        if production is not None:
            production.stop()
        redis.kill()
        cluster.remove()
    report(result, args, alive)
    _tracebacks(root / "api.log", root / "worker.log")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
