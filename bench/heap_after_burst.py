"""How much memory does a process keep after a burst of large image decodes, how much
does handing freed memory back (app/memory.py, malloc_trim) return, and how long does
the burst hold the GIL from the process's other threads?

Run ``.venv/bin/python bench/heap_after_burst.py``. Each time, a fresh process
decodes ``--images`` PNGs declaring ``--side`` x ``--side`` px on ``--threads`` threads at
once (as uploads' checks and derivatives do: ml.imageio.load_image, full decode), drops
them, waits a second and prints its resident memory before, at the peak and after,
then after ``malloc_trim``. Meanwhile another thread sleeps 2 ms at a time and records
how late it wakes: what a request's thread waits for the GIL while the burst runs.
Both the service's image memory (``map_images_from_the_system``: 64 MiB blocks mapped
from the system) and Pillow's default (16 MiB blocks from the heap) are measured,
alternating, ``--repeats`` times each, and the medians printed with their ratio.
Not a test: nothing asserts.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import gc, io, json, struct, sys, threading, time, zlib
sys.path.insert(0, sys.argv[1])
side, images, threads = int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
from app.memory import give_back_freed_memory, map_images_from_the_system
from ml.imageio import load_image
from PIL import Image
if sys.argv[5] == "service":
    map_images_from_the_system()

def rss():
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS"):
            return int(line.split()[1]) // 1024
def hwm():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM"):
            return int(line.split()[1]) // 1024

def chunk(kind, data):
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
c = zlib.compressobj(9)
row = b"\x00" + bytes([20, 110, 70]) * side
idat = b"".join(c.compress(row) for _ in range(side)) + c.flush()
png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", side, side, 8, 2, 0, 0, 0))
       + chunk(b"IDAT", idat) + chunk(b"IEND", b""))
# Pillow loads its format plugins on the first open, holding the GIL: not the burst's.
warm = io.BytesIO()
Image.new("RGB", (8, 8)).save(warm, format="PNG")
load_image(warm.getvalue())
gc.collect()
before = rss()
late, stop = [], threading.Event()
def tick():
    while not stop.is_set():
        asked = time.perf_counter()
        time.sleep(0.002)
        late.append(time.perf_counter() - asked - 0.002)
def work():
    for _ in range(images // threads):
        loaded = load_image(png)
        del loaded
ticker = threading.Thread(target=tick)
ticker.start()
started = time.perf_counter()
pool = [threading.Thread(target=work) for _ in range(threads)]
for t in pool: t.start()
for t in pool: t.join()
seconds = time.perf_counter() - started
stop.set()
ticker.join()
late.sort()
gc.collect()
time.sleep(1)
after = rss()
give_back_freed_memory()
trimmed = rss()
print(json.dumps({
    "before": before, "peak": hwm(), "after": after, "after_trim": trimmed,
    "seconds": seconds, "late_p99_ms": late[int(0.99 * (len(late) - 1))] * 1000,
    "late_max_ms": late[-1] * 1000,
}))
"""


MEMORY = ("service", "pillow-default")
FIELDS = (
    ("before", "before MiB", "{:10.0f}"),
    ("peak", "peak MiB", "{:10.0f}"),
    ("after", "after MiB", "{:10.0f}"),
    ("after_trim", "trim MiB", "{:10.0f}"),
    ("seconds", "burst s", "{:10.2f}"),
    ("late_p99_ms", "GIL p99 ms", "{:10.1f}"),
    ("late_max_ms", "GIL max ms", "{:10.1f}"),
)


def run(side: int, images: int, threads: int, memory: str) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(REPO_ROOT), str(side), str(images), str(threads),
         memory],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    result: dict[str, float] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--side", type=int, default=6000)
    parser.add_argument("--images", type=int, default=6)
    parser.add_argument("--threads", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    cpu = next(
        (line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
         if line.startswith("model name")), "unknown",
    )  # fmt: skip
    print(
        f"CPU: {cpu}; {args.images} decodes of {args.side}x{args.side} px on {args.threads} "
        f"threads, medians of {args.repeats} runs each"
    )
    runs: dict[str, list[dict[str, float]]] = {memory: [] for memory in MEMORY}
    for _ in range(args.repeats):
        for memory in MEMORY:  # alternating, so drift in the machine hits both
            runs[memory].append(run(args.side, args.images, args.threads, memory))
    med = {
        memory: {key: statistics.median(r[key] for r in done) for key, _, _ in FIELDS}
        for memory, done in runs.items()
    }
    print(f"{'image memory':16s}" + "".join(f"{title:>11s}" for _, title, _ in FIELDS))
    for memory in MEMORY:
        row = "".join(" " + fmt.format(med[memory][key]) for key, _, fmt in FIELDS)
        print(f"{memory:16s}{row}")
    ratio = "".join(
        f" {med['service'][key] / med['pillow-default'][key]:10.2f}"
        if med["pillow-default"][key]
        else f" {'-':>10s}"
        for key, _, _ in FIELDS
    )
    print(f"{'service/default':16s}{ratio}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
