"""Upload benchmark (a script, not a test): a folder of survey photos over loopback.

    .venv/bin/python -m bench.upload                        # 500 photos, 3 runs
    .venv/bin/python -m bench.upload --link-mbit 1000       # paced to a 1 Gbit/s link
    git worktree add /tmp/before main
    .venv/bin/python -m bench.upload --baseline /tmp/before # this checkout next to another

It starts the API (``uvicorn app.main:create_app`` with this interpreter and a
temporary SQLite database and file store) and uploads ``--photos`` distinct
survey-sized JPEGs (4624 x 2600 px, about ``--photo-mb`` MB each, or variants of
``--photo``) the way the web UI sends a folder: ``--per-request`` files per request,
``--in-flight`` requests at once, each on its own connection. With ``--link-mbit`` the
client sends no faster than that link would carry. Every run uploads new content (no
duplicates) into its own project.

With ``--baseline TREE`` a second server runs the code of another checkout (same
interpreter and packages, PYTHONPATH=TREE, its own database seeded by its own code),
and the runs alternate between the two (order swapped every pair), so both see the
same drift in disk and CPU speed. Prints each run's seconds and MB/s, the medians,
the server's CPU seconds per run, the ratios of median seconds and of median server
CPU seconds (this / baseline), the CPU model and the load average.
"""

from __future__ import annotations

import argparse
import io
import os
import secrets
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
from PIL import Image

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from bench.serve import free_port, wait_until_serving  # noqa: E402
from ml.device import cpu_model  # noqa: E402

MB = 1024 * 1024
SURVEY_SIZE = (4624, 2600)
# Requests the web UI keeps in flight (frontend/js/upload.js, UPLOADS_IN_FLIGHT).
WEB_UI_IN_FLIGHT = 2
PIECE = 256 * 1024

# Seeds a side's database with its own code (run with PYTHONPATH=<its checkout>).
SEED = """
import sys
from app import migrate
from app.auth import service as auth_service
from app.db import create_db_engine, make_sessionmaker
from app.models import load_all_models
from app.projects import service as project_service
from app.projects.schemas import ProjectCreate
url, runs = sys.argv[1], int(sys.argv[2])
migrate.upgrade(url)
load_all_models()
with make_sessionmaker(create_db_engine(url))() as session:
    user = auth_service.create_user(session, "bench@example.org", "bench-password")
    _, token = auth_service.create_api_token(session, user, "bench")
    ids = [
        project_service.create_project(session, ProjectCreate(name=f"run {n}"), user).id
        for n in range(runs)
    ]
    session.commit()
print(token, *ids)
"""


def survey_photo(target_bytes: int, seed: int) -> bytes:
    """A survey-photo-like JPEG (smooth scene plus sensor noise) near ``target_bytes``."""
    rng = np.random.default_rng(seed)
    width, height = SURVEY_SIZE
    scene = Image.fromarray(rng.integers(0, 256, (26, 46, 3), dtype=np.uint8))
    base = np.asarray(scene.resize(SURVEY_SIZE, Image.Resampling.BICUBIC), dtype=np.int16)
    noise = rng.normal(0, 1, (height, width, 1)).astype(np.float32)
    sigma, data = 5.0, b""
    for _ in range(4):
        pixels = np.clip(base + noise * sigma, 0, 255).astype(np.uint8)
        out = io.BytesIO()
        Image.fromarray(pixels).save(out, format="JPEG", quality=85)
        data = out.getvalue()
        if abs(len(data) - target_bytes) < 0.05 * target_bytes:
            break
        sigma *= (target_bytes / len(data)) ** 1.3
    return data


def variant(jpeg: bytes, index: int) -> bytes:
    """The same JPEG with a distinct comment segment, so every file has its own hash."""
    text = f"bench image {index}".encode()
    return jpeg[:2] + b"\xff\xfe" + (len(text) + 2).to_bytes(2, "big") + text + jpeg[2:]


class Link:
    """Paces everything sent through it to ``mbit`` Mbit/s (0: unpaced)."""

    def __init__(self, mbit: float) -> None:
        self.bytes_per_s = mbit * 1e6 / 8
        self._next = time.perf_counter()
        self._lock = threading.Lock()

    def send(self, data: bytes) -> Iterator[bytes]:
        for offset in range(0, len(data), PIECE):
            piece = data[offset : offset + PIECE]
            if self.bytes_per_s:
                # Every lane shares the one link: each piece takes the next free slot.
                with self._lock:
                    now = time.perf_counter()
                    slot = max(self._next, now)
                    self._next = slot + len(piece) / self.bytes_per_s
                if slot > now:
                    time.sleep(slot - now)
            yield piece


def multipart(files: list[tuple[str, bytes]]) -> tuple[bytes, str]:
    boundary = secrets.token_hex(16)
    body = bytearray()
    for name, data in files:
        body += (
            f'--{boundary}\r\nContent-Disposition: form-data; name="files"; '
            f'filename="{name}"\r\nContent-Type: image/jpeg\r\n\r\n'
        ).encode()
        body += data + b"\r\n"
    body += f"--{boundary}--\r\n".encode()
    return bytes(body), f"multipart/form-data; boundary={boundary}"


@dataclass
class Side:
    name: str
    tree: Path
    root: Path
    token: str = ""
    projects: list[int] = field(default_factory=list)
    server: subprocess.Popen[bytes] | None = None
    port: int = 0
    seconds: list[float] = field(default_factory=list)
    cpu_s: list[float] = field(default_factory=list)

    def env(self) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith("SEAGRASS_")}
        env.update(
            PYTHONPATH=str(self.tree),
            SEAGRASS_DATABASE_URL=f"sqlite:///{self.root / 'seagrass.db'}",
            SEAGRASS_STORAGE_DIR=str(self.root / "files"),
            SEAGRASS_BROKER_DIR=str(self.root / "broker"),
            SEAGRASS_SECRET_KEY="bench",
            SEAGRASS_LOG_LEVEL="WARNING",
            SEAGRASS_FRONTEND_DIR=str(self.root / "no-frontend"),
        )
        return env

    def start(self, runs: int) -> None:
        self.root.mkdir(parents=True)
        seeded = subprocess.run(
            [sys.executable, "-c", SEED, self.env()["SEAGRASS_DATABASE_URL"], str(runs)],
            env=self.env(), cwd=self.tree, check=True, capture_output=True, text=True,
        )  # fmt: skip
        self.token, *ids = seeded.stdout.split()
        self.projects = [int(i) for i in ids]
        self.port = free_port()
        log = self.root / "server.log"
        with log.open("wb") as out:
            process = subprocess.Popen(
                [sys.executable, "-m", "uvicorn", "app.main:create_app", "--factory",
                 "--host", "127.0.0.1", "--port", str(self.port), "--log-level", "warning",
                 "--no-access-log"],
                cwd=self.tree, env=self.env(), stdout=out, stderr=subprocess.STDOUT,
            )  # fmt: skip
        self.server = wait_until_serving(process, self.port, log)

    def stop(self) -> None:
        if self.server is not None:
            self.server.terminate()
            self.server.wait(30)

    def server_cpu_s(self) -> float:
        assert self.server is not None
        fields = Path(f"/proc/{self.server.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def upload_folder(side: Side, run: int, photos: list[bytes], args: argparse.Namespace) -> None:
    """One folder upload into the side's project for ``run``; records its seconds."""
    url = f"http://127.0.0.1:{side.port}/api/v1/projects/{side.projects[run]}/images"
    offset = run * len(photos)
    requests = [
        [(f"IMG_{offset + i:05d}.jpg", photos[i]) for i in range(start, start + args.per_request)]
        for start in range(0, len(photos), args.per_request)
    ]
    bodies = [multipart(files) for files in requests]
    link = Link(args.link_mbit)
    headers = {"Authorization": f"Bearer {side.token}"}
    lanes = [httpx.Client(headers=headers, timeout=300) for _ in range(args.in_flight)]
    queue = iter(bodies)
    lock = threading.Lock()

    def lane_sends(lane: httpx.Client) -> int:
        stored = 0
        while True:
            with lock:
                item = next(queue, None)
            if item is None:
                return stored
            body, content_type = item
            response = lane.post(url, content=link.send(body), headers={
                "Content-Type": content_type, "Content-Length": str(len(body))})  # fmt: skip
            response.raise_for_status()
            stored += sum(1 for f in response.json()["files"] if f["status"] == "stored")

    try:
        for lane in lanes:
            lane.get(f"http://127.0.0.1:{side.port}/healthz").raise_for_status()
        os.sync()
        cpu_before = side.server_cpu_s()
        started = time.perf_counter()
        with ThreadPoolExecutor(args.in_flight) as pool:
            stored = sum(pool.map(lane_sends, lanes))
        elapsed = time.perf_counter() - started
        cpu = side.server_cpu_s() - cpu_before
    finally:
        for lane in lanes:
            lane.close()
    if stored != len(photos):
        raise SystemExit(f"{side.name}: {stored} of {len(photos)} photos stored")
    side.seconds.append(elapsed)
    side.cpu_s.append(cpu)
    total = sum(map(len, photos)) / MB
    print(
        f"{side.name:9s} run {run + 1}: {elapsed:6.2f} s, {total / elapsed:6.1f} MB/s, "
        f"server CPU {cpu:5.1f} s, load {os.getloadavg()[0]:.2f}",
        flush=True,
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--photos", type=int, default=500)
    parser.add_argument("--photo-mb", type=float, default=2.0, help="size of each photo")
    parser.add_argument("--photo", type=Path, help="a JPEG to send variants of instead")
    parser.add_argument("--per-request", type=int, default=10)
    parser.add_argument("--in-flight", type=int, default=WEB_UI_IN_FLIGHT)
    parser.add_argument("--runs", type=int, default=3, help="folder uploads per side")
    parser.add_argument("--link-mbit", type=float, default=0.0, help="0: loopback unpaced")
    parser.add_argument("--baseline", type=Path, help="another checkout to compare with")
    args = parser.parse_args()
    base = args.photo.read_bytes() if args.photo else survey_photo(int(args.photo_mb * MB), 1)
    work = Path(tempfile.mkdtemp(prefix="seagrass-upload-bench-"))
    sides = [Side("this", REPO, work / "this")]
    if args.baseline is not None:
        sides.append(Side("baseline", args.baseline.resolve(), work / "baseline"))
    print(f"CPU: {cpu_model()} ({os.cpu_count()} logical CPUs, shared with the client)")
    print(
        f"{args.photos} photos of {len(base) / MB:.2f} MB, {args.per_request} per request, "
        f"{args.in_flight} in flight, "
        + (f"paced to {args.link_mbit:g} Mbit/s" if args.link_mbit else "loopback unpaced")
        + f"; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}",
        flush=True,
    )
    try:
        for side in sides:
            side.start(args.runs)
        for run in range(args.runs):
            order = sides if run % 2 == 0 else sides[::-1]
            for side in order:
                photos = [
                    variant(base, (run * len(sides) + sides.index(side)) * args.photos + i)
                    for i in range(args.photos)
                ]
                upload_folder(side, run, photos, args)
    finally:
        for side in sides:
            side.stop()
        shutil.rmtree(work, ignore_errors=True)
    total = args.photos * len(base) / MB
    for side in sides:
        median = statistics.median(side.seconds)
        print(
            f"{side.name:9s} median {median:6.2f} s, {total / median:6.1f} MB/s, "
            f"server CPU {statistics.median(side.cpu_s):5.1f} s per folder "
            f"({side.tree})"
        )
    if len(sides) == 2:
        ratio = statistics.median(sides[0].seconds) / statistics.median(sides[1].seconds)
        cpu = statistics.median(sides[0].cpu_s) / statistics.median(sides[1].cpu_s)
        print(f"median seconds this / baseline: {ratio:.2f} (target <= 1.2)")
        print(f"median server CPU this / baseline: {cpu:.2f} (steadier on a busy machine)")
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
