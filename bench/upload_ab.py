"""Upload speed of this checkout next to a baseline checkout, on the same machine in
one run (a script, not a test).

    git worktree add /tmp/baseline 61824be
    .venv/bin/python -m bench.upload_ab /tmp/baseline --pairs 4

Each checkout's server (this interpreter and its packages, the checkout's own code,
its own temporary SQLite database and file store, seeded by this checkout: the schemas
must match) takes turns with the other, ``--rounds`` rounds of bench/api.py's upload
measurement each (200 files of ~2 MB, 10 per request, two requests in flight as the
web UI sends them unless ``--in-flight`` says otherwise, next to the disk's raw write
speeds), the order swapped every pair, so both see the same drift in disk and CPU
speed. Prints each pair's medians and ratio, the median ratio, and the server CPU time
per MB of each side.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.api import (  # noqa: E402
    MB,
    WEB_UI_IN_FLIGHT,
    _free_port,
    _photo_jpeg,
    seed,
    start_server,
    upload_rounds,
    variants_used,
)


@dataclass
class Side:
    name: str
    server: subprocess.Popen[bytes]
    url: str
    token: str
    storage_dir: Path
    uploads_done: int = 0


@contextlib.contextmanager
def serving(name: str, repo: Path, work: Path) -> Iterator[Side]:
    work.mkdir(parents=True)
    database_url = f"sqlite:///{work / 'bench.db'}"
    storage_dir = work / "files"
    seeded = seed(database_url, storage_dir, 10, 1)
    env = {
        **os.environ,
        "SEAGRASS_DATABASE_URL": database_url,
        "SEAGRASS_STORAGE_DIR": str(storage_dir),
        "SEAGRASS_LOG_LEVEL": "WARNING",
        "PYTHONPATH": str(repo),
    }
    port = _free_port()
    server = start_server(env, port, work / "server.log", repo=repo)
    url = f"http://127.0.0.1:{port}/api/v1/projects/{seeded['project_id']}/images"
    try:
        yield Side(name, server, url, seeded["token"], storage_dir)
    finally:
        server.terminate()
        server.wait(timeout=30)


def measure(side: Side, base_jpeg: bytes, args: argparse.Namespace) -> tuple[float, float]:
    """Median upload MB/s and server CPU ms per MB over ``args.rounds`` rounds."""
    with httpx.Client(headers={"Authorization": f"Bearer {side.token}"}, timeout=120) as client:
        rounds = upload_rounds(
            client, side.url, base_jpeg, side.storage_dir, args, side.server.pid,
            first_variant=side.uploads_done,
        )  # fmt: skip
    side.uploads_done += variants_used(args)
    speed = statistics.median(r["mb_per_s"] for r in rounds)
    cpu = statistics.median(r.get("server_cpu_ms_per_mb", float("nan")) for r in rounds)
    return speed, cpu


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("baseline", type=Path, help="another checkout of this project")
    parser.add_argument("--pairs", type=int, default=4)
    parser.add_argument("--rounds", type=int, default=3, help="upload rounds per turn")
    parser.add_argument("--uploads", type=int, default=200)
    parser.add_argument("--per-request", type=int, default=10)
    parser.add_argument(
        "--in-flight", type=int, nargs="+", default=[WEB_UI_IN_FLIGHT],
        help="requests in flight at once (bench/api.py); the first is compared",
    )  # fmt: skip
    args = parser.parse_args()
    baseline = args.baseline.resolve()
    if not (baseline / "app" / "main.py").is_file():
        parser.error(f"{baseline} is not a checkout of this project (no app/main.py)")
    work = Path(tempfile.mkdtemp(prefix="seagrass-bench-ab-"))
    base_jpeg = _photo_jpeg(2 * MB, 1)
    ratios: list[float] = []
    cpu: dict[str, list[float]] = {"this": [], "baseline": []}
    try:
        with (
            serving("this", REPO, work / "this") as this,
            serving("baseline", baseline, work / "baseline") as base,
        ):
            for pair in range(args.pairs):
                order = (base, this) if pair % 2 == 0 else (this, base)
                speeds = {}
                for side in order:
                    speeds[side.name], side_cpu = measure(side, base_jpeg, args)
                    cpu[side.name].append(side_cpu)
                ratios.append(speeds["this"] / speeds["baseline"])
                print(
                    f"pair {pair + 1}: this {speeds['this']:.1f} MB/s, baseline "
                    f"{speeds['baseline']:.1f} MB/s (ratio {ratios[-1]:.2f})",
                    flush=True,
                )
    finally:
        shutil.rmtree(work, ignore_errors=True)
    print(
        f"upload this / baseline ({baseline}): median ratio {statistics.median(ratios):.2f} "
        f"over {len(ratios)} pairs (per pair {', '.join(f'{r:.2f}' for r in ratios)}); "
        f"server CPU per MB median: this {statistics.median(cpu['this']):.2f} ms, "
        f"baseline {statistics.median(cpu['baseline']):.2f} ms"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
