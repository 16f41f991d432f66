"""Serving benchmark: ``POST /api/v1/predict`` latency and throughput over loopback.

Run ``.venv/bin/python bench/serve.py`` (``--quick`` for fewer requests). For each
resolution it starts the real server (a ``uvicorn`` subprocess on 127.0.0.1 with a
temporary SQLite database and file store, untrained SeaFeats and SeaCLIP bundles
registered and active, so every request runs the two-model ensemble), then:

* times single-image inference with ``ml.predictor.Predictor`` on the same bundles, image
  and settings (the path bench/inference.py times: decode + both models + ensemble) in
  a fresh process with no server running, before and after the server's series;
* sends bounded numbers of requests from 1, 2 and 4 client threads (httpx, one
  connection per thread) and prints p50/p99 latency, throughput and errors;
* prints p50 at 1 client / the median single-image time (target <= 1.5) and the error
  count (target 0).

Resolutions: reduced (each model at ``--patch-size`` px per cell, 128 by default, on the
sample photo upscaled to 4624x2600) and full (native resolution, the same 4624x2600
JPEG). Not a test: nothing here asserts.
"""

from __future__ import annotations

import argparse
import io
import os
import secrets
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import torch
from PIL import Image

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from ml.bundle import load_bundle, new_bundle, save_bundle  # noqa: E402
from ml.predictor import Predictor  # noqa: E402

CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]
ROWS, COLS = 5, 8
WIDTH, HEIGHT = 4624, 2600
DEFAULT_PHOTO = REPO_ROOT.parent / "shared" / "data" / "luderick-example.jpg"


@dataclass
class Run:
    clients: int
    latencies: list[float]
    errors: int
    wall: float

    def line(self, label: str) -> str:
        lat = sorted(self.latencies)
        if not lat:
            return (
                f"{label:8s} clients={self.clients}  no successful requests, errors={self.errors}"
            )
        p50 = statistics.median(lat)
        p99 = lat[min(len(lat) - 1, max(0, round(0.99 * len(lat)) - 1))]
        return (
            f"{label:8s} clients={self.clients}  n={len(lat) + self.errors:3d}  "
            f"p50 {p50 * 1000:8.1f} ms  p99 {p99 * 1000:8.1f} ms  "
            f"throughput {len(lat) / self.wall:6.2f} req/s  errors {self.errors}"
        )


def make_jpeg(photo: Path) -> bytes:
    with Image.open(photo) as source:
        image = source.convert("RGB").resize((WIDTH, HEIGHT), Image.Resampling.BICUBIC)
    out = io.BytesIO()
    image.save(out, format="JPEG", quality=92)
    return out.getvalue()


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def prepare(
    root: Path, patch_size: int, database_url: str | None = None
) -> tuple[str, int, list[Path]]:
    """A migrated database (``root``/seagrass.db unless ``database_url`` names one)
    with a user, an API token, a project and two active versions; returns (token,
    project id, bundle paths)."""
    from app import migrate
    from app.auth import service as auth_service
    from app.db import create_db_engine, make_sessionmaker, utcnow
    from app.modelversions.models import ModelVersion
    from app.projects.models import DEFAULT_CLASSES, DEFAULT_PROMPTS, Project
    from app.storage import LocalStorage

    url = database_url or f"sqlite:///{root / 'seagrass.db'}"
    migrate.upgrade(url)
    engine = create_db_engine(url)
    store = LocalStorage(root / "files")
    paths = []
    with make_sessionmaker(engine)() as session:
        user = auth_service.create_user(session, "bench@example.org", secrets.token_hex(8))
        _, token = auth_service.create_api_token(session, user, "bench")
        project = Project(
            name="bench",
            classes=[dict(c) for c in DEFAULT_CLASSES],
            grid_rows=ROWS,
            grid_cols=COLS,
            prompts=dict(DEFAULT_PROMPTS),
            created_by=user.id,
        )
        session.add(project)
        session.flush()
        from app.auth.models import Membership

        session.add(Membership(project_id=project.id, user_id=user.id, role="admin"))
        for seed, kind in enumerate(("seafeats", "seaclip")):
            torch.manual_seed(seed)
            path = root / f"{kind}.pt"
            save_bundle(
                new_bundle(kind, CLASSES, rows=ROWS, cols=COLS, patch_size=patch_size), path
            )
            paths.append(path)
            stored = store.put_bytes(path.read_bytes())
            session.add(
                ModelVersion(
                    project_id=project.id,
                    kind=kind,
                    file_key=stored.key,
                    file_sha256=stored.key,
                    file_size=stored.size,
                    classes=CLASSES,
                    status="active",
                    promoted_at=utcnow(),
                )
            )
        session.commit()
        project_id = project.id
    engine.dispose()
    return token, project_id, paths


def start_server(
    root: Path, port: int, native: bool, threads: int, compile: bool
) -> subprocess.Popen[bytes]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SEAGRASS_")}
    env.update(
        SEAGRASS_DATABASE_URL=f"sqlite:///{root / 'seagrass.db'}",
        SEAGRASS_STORAGE_DIR=str(root / "files"),
        SEAGRASS_BROKER_DIR=str(root / "broker"),
        SEAGRASS_SECRET_KEY="bench",
        SEAGRASS_LOG_LEVEL="WARNING",
        SEAGRASS_PREDICT_RATE_PER_MINUTE="0",
        SEAGRASS_PREDICT_MAX_CONCURRENT="4",
        SEAGRASS_PREDICT_MAX_CONCURRENT_PER_TOKEN="4",
        SEAGRASS_PREDICT_TORCH_THREADS=str(threads),
        SEAGRASS_PREDICT_PATCH_SIZE="-1" if native else "0",
        SEAGRASS_PREDICT_COMPILE="true" if compile else "false",
        SEAGRASS_FRONTEND_DIR=str(root / "no-frontend"),
        PYTHONPATH=str(REPO_ROOT),
    )
    argv = [
        sys.executable, "-m", "uvicorn", "app.main:create_app", "--factory",
        "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning",
    ]  # fmt: skip
    with (root / "server.log").open("wb") as log:
        # The child keeps its own copy of the descriptor.
        process = subprocess.Popen(argv, env=env, cwd=REPO_ROOT, stderr=log)
    return wait_until_serving(process, port, root / "server.log")


def wait_until_serving(
    process: subprocess.Popen[bytes], port: int, log: Path
) -> subprocess.Popen[bytes]:
    """Wait for the server's /healthz (at most 120 s); exit with its log if it dies."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                return process
        except httpx.HTTPError:
            pass
        if process.poll() is not None:
            raise SystemExit(f"server exited:\n{log.read_text()[-3000:]}")
        time.sleep(0.2)
    process.kill()
    raise SystemExit("server did not start within 120 s")


def load_clients(
    url: str, token: str, project_id: int, data: bytes, clients: int, total: int
) -> Run:
    latencies: list[float] = []
    errors = [0]
    lock = threading.Lock()
    counter = [0]

    def client() -> None:
        with httpx.Client(timeout=600, headers={"Authorization": f"Bearer {token}"}) as http:
            while True:
                with lock:
                    if counter[0] >= total:
                        return
                    counter[0] += 1
                start = time.perf_counter()
                try:
                    response = http.post(
                        url,
                        params={"project_id": project_id},
                        files={"file": ("frame.jpg", data, "image/jpeg")},
                    )
                    ok = (
                        response.status_code == 200
                        and len(response.json()["patches"]) == ROWS * COLS
                    )
                except httpx.HTTPError:
                    ok = False
                elapsed = time.perf_counter() - start
                with lock:
                    if ok:
                        latencies.append(elapsed)
                    else:
                        errors[0] += 1

    threads = [threading.Thread(target=client) for _ in range(clients)]
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return Run(clients, latencies, errors[0], time.perf_counter() - start)


def make_predictor(paths: list[Path], native: bool, compile: bool) -> Predictor:
    """The Predictor the server builds (same bundles, grid, size, precision)."""
    return Predictor(
        [load_bundle(p) for p in paths],
        rows=ROWS,
        cols=COLS,
        patch_size=None if native else ...,
        compile=compile,
    )


def single_image_times(
    paths: list[Path], native: bool, compile: bool, image: Path, runs: int
) -> list[float]:
    """Seconds per ``Predictor.predict`` of the JPEG bytes (decode + both models +
    ensemble: what bench/inference.py times), after two warm-up calls."""
    predictor = make_predictor(paths, native, compile)
    data = image.read_bytes()
    for _ in range(2):  # oneDNN primitives, compiled graphs
        predictor.predict(data)
    times = []
    for _ in range(runs):
        started = time.perf_counter()
        predictor.predict(data)
        times.append(time.perf_counter() - started)
    return times


def baseline_in_subprocess(
    paths: list[Path], native: bool, args: argparse.Namespace, image: Path, runs: int
) -> list[float]:
    """The single-image time in a fresh process with no server running, so neither
    steals the other's cores or caches (timed in-process next to the server, the
    figure was distorted several times over)."""
    argv = [
        sys.executable, str(Path(__file__).resolve()), "--single-image", str(image),
        "--runs", str(runs), "--threads", str(args.threads),
        *(["--native"] if native else []), *(["--compile"] if args.compile else []),
        *[str(p) for p in paths],
    ]  # fmt: skip
    done = subprocess.run(argv, capture_output=True, text=True, check=False, cwd=REPO_ROOT)
    if done.returncode != 0:
        raise SystemExit(f"single-image baseline failed:\n{done.stderr[-3000:]}")
    return [float(x) for x in done.stdout.split()]


def bench(label: str, native: bool, args: argparse.Namespace, data: bytes) -> int:
    with tempfile.TemporaryDirectory(prefix="seagrass-bench-serve-") as tmp:
        root = Path(tmp)
        token, project_id, paths = prepare(root, args.patch_size)
        image = root / "frame.jpg"
        image.write_bytes(data)
        size = "native" if native else f"{args.patch_size} px/cell"
        print(
            f"\n== {label}: {WIDTH}x{HEIGHT} JPEG, {ROWS}x{COLS} grid, SeaFeats+SeaCLIP at {size}",
            flush=True,
        )
        runs = args.requests(native, 1)
        singles = baseline_in_subprocess(paths, native, args, image, runs)
        single = statistics.median(singles)
        print(
            f"single-image Predictor.predict (fresh process, no server): median "
            f"{single * 1000:.1f} ms (n={len(singles)}, min {min(singles) * 1000:.1f}, "
            f"max {max(singles) * 1000:.1f})",
            flush=True,
        )
        port = free_port()
        server = start_server(root, port, native, args.threads, args.compile)
        url = f"http://127.0.0.1:{port}/api/v1/predict"
        series: list[Run] = []
        try:
            warm = load_clients(url, token, project_id, data, 1, 3)  # loads and warms the models
            if warm.errors:
                log = (root / "server.log").read_text()[-2000:]
                print(f"{label}: warm-up failed; server log:\n{log}")
                return warm.errors
            for clients in (1, 2, 4):
                run = load_clients(
                    url, token, project_id, data, clients, args.requests(native, clients)
                )
                print(run.line(label), flush=True)
                series.append(run)
        finally:
            server.terminate()
            server.wait(30)
        after = baseline_in_subprocess(paths, native, args, image, runs)
        print(
            f"single-image again after the server stopped: median "
            f"{statistics.median(after) * 1000:.1f} ms (n={len(after)})"
        )
        p50 = statistics.median(series[0].latencies) if series[0].latencies else float("nan")
        baseline = statistics.median(singles + after)
        errors = sum(run.errors for run in series)
        verdict = "met" if p50 <= 1.5 * baseline and not errors else "NOT met"
        print(
            f"ratio p50 (1 client) / single-image time (median of both baseline runs, "
            f"{baseline * 1000:.1f} ms): {p50 / baseline:.2f} (target <= 1.5); "
            f"errors: {errors} (target 0): {verdict}",
            flush=True,
        )
        return errors


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--photo", type=Path, default=DEFAULT_PHOTO)
    parser.add_argument("--patch-size", type=int, default=128, help="reduced resolution per cell")
    parser.add_argument(
        "--threads", type=int, default=os.cpu_count() or 1, help="server torch threads"
    )
    parser.add_argument("--compile", action="store_true", help="torch.compile (server and single)")
    parser.add_argument("--quick", action="store_true", help="fewer requests")
    parser.add_argument("--skip-native", action="store_true")
    # Internal: the baseline subprocess (prints one time per line, in seconds).
    parser.add_argument("--single-image", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--runs", type=int, default=5, help=argparse.SUPPRESS)
    parser.add_argument("--native", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("bundles", nargs="*", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.single_image is not None:
        torch.set_num_threads(args.threads)
        times = single_image_times(
            args.bundles, args.native, args.compile, args.single_image, args.runs
        )
        print("\n".join(f"{t:.6f}" for t in times))
        return 0
    args.requests = lambda native, clients: (
        (2 if args.quick else 4) * clients if native else (6 if args.quick else 15) * clients
    )
    # SIGTERM (e.g. a timeout) still stops the server subprocess via the finally blocks.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    torch.set_num_threads(args.threads)
    data = make_jpeg(args.photo)
    print(
        f"torch {torch.__version__}, {os.cpu_count()} CPU(s), torch threads {args.threads}, "
        f"compile {args.compile}, JPEG {len(data) / 1e6:.1f} MB"
    )
    errors = bench("reduced", False, args, data)
    if not args.skip_native:
        errors += bench("full", True, args, data)
    return 1 if errors else 0


if __name__ == "__main__":
    raise SystemExit(main())
