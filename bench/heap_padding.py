"""What keeping freed heap memory (app.memory) saves when receiving uploads (a script,
not a test).

    .venv/bin/python -m bench.heap_padding --pairs 3

bench/http_ceiling.py's bare routes (read the body; receive and multipart-parse it as
the upload does, files dropped) served by uvicorn with the service's heap padding and
with glibc's defaults, in turns (order swapped every pair), each sent bench/api.py's
upload requests (200 files of ~2 MB, 10 per request, one at a time). Prints MB/s and
the server's CPU time per MB for each, medians over the pairs and their ratios.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

import httpx

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench.api import (  # noqa: E402
    MB,
    _free_port,
    _photo_jpeg,
    _variant,
    process_cpu_seconds,
    start_server,
    upload_speed,
)

ROUTES = ("read", "parse")
VARIANTS = {"padded": "0", "glibc defaults": "1"}


def measure(glibc_defaults: str, blobs: list[bytes], work: Path) -> dict[str, tuple[float, float]]:
    """Per route: MB/s and server CPU ms per MB."""
    env = {
        **os.environ,
        "PYTHONPATH": str(REPO),
        "SEAGRASS_BENCH_GLIBC_DEFAULTS": glibc_defaults,
    }
    port = _free_port()
    server = start_server(env, port, work / "ceiling.log", "bench.http_ceiling:app")
    figures = {}
    try:
        with httpx.Client(timeout=60) as client:
            for route in ROUTES:
                url = f"http://127.0.0.1:{port}/{route}"
                upload_speed(client, url, blobs[:10], 10, counted=False)  # warm-up
                before = process_cpu_seconds(server.pid)
                done = upload_speed(client, url, blobs, 10, counted=False)
                after = process_cpu_seconds(server.pid)
                known = before is not None and after is not None
                cpu = (after - before) * 1000 / done["mb"] if known else float("nan")
                figures[route] = (done["mb_per_s"], cpu)
    finally:
        server.terminate()
        server.wait(timeout=30)
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--uploads", type=int, default=200)
    args = parser.parse_args()
    base = _photo_jpeg(2 * MB, 1)
    blobs = [_variant(base, i) for i in range(args.uploads)]
    results: dict[str, list[dict[str, tuple[float, float]]]] = {v: [] for v in VARIANTS}
    with tempfile.TemporaryDirectory(prefix="seagrass-bench-heap-") as tmp:
        for pair in range(args.pairs):
            order = list(VARIANTS) if pair % 2 == 0 else list(reversed(VARIANTS))
            for name in order:
                results[name].append(measure(VARIANTS[name], blobs, Path(tmp)))
                row = ", ".join(
                    f"{route} {mb:.1f} MB/s, {cpu:.2f} ms CPU per MB"
                    for route, (mb, cpu) in results[name][-1].items()
                )
                print(f"pair {pair + 1}, {name}: {row}", flush=True)
    print()
    for route in ROUTES:
        speed = {n: statistics.median(r[route][0] for r in results[n]) for n in VARIANTS}
        cpu = {n: statistics.median(r[route][1] for r in results[n]) for n in VARIANTS}
        print(
            f"{route}: padded {speed['padded']:.1f} MB/s, {cpu['padded']:.2f} ms CPU per MB; "
            f"glibc defaults {speed['glibc defaults']:.1f} MB/s, "
            f"{cpu['glibc defaults']:.2f} ms CPU per MB; padded / defaults: speed "
            f"{speed['padded'] / speed['glibc defaults']:.2f}x, CPU per MB "
            f"{cpu['padded'] / cpu['glibc defaults']:.2f}x (medians over {args.pairs} pairs)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
