"""How much memory does a process keep after a burst of large image decodes, and how
much does handing freed memory back (app/memory.py, malloc_trim) return?

Run ``.venv/bin/python bench/heap_after_burst.py``. Each time, a fresh process
decodes ``--images`` PNGs declaring ``--side`` x ``--side`` px on ``--threads`` threads at
once (as uploads' checks and derivatives do: ml.imageio.load_image, full decode), drops
them, waits a second and prints its resident memory before, at the peak and after,
then after ``malloc_trim``. Repeats ``--repeats`` times and prints the medians.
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
from app.memory import give_back_freed_memory
from ml.imageio import load_image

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
gc.collect()
before = rss()
def work():
    for _ in range(images // threads):
        loaded = load_image(png)
        del loaded
pool = [threading.Thread(target=work) for _ in range(threads)]
for t in pool: t.start()
for t in pool: t.join()
gc.collect()
time.sleep(1)
after = rss()
give_back_freed_memory()
trimmed = rss()
print(json.dumps({"before": before, "peak": hwm(), "after": after, "after_trim": trimmed}))
"""


def run(side: int, images: int, threads: int) -> dict[str, int]:
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(REPO_ROOT), str(side), str(images), str(threads)],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    result: dict[str, int] = json.loads(out.stdout.strip().splitlines()[-1])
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
        f"CPU: {cpu}; {args.images} decodes of {args.side}x{args.side} px on {args.threads} threads"
    )
    print(f"{'before':>8s} {'peak':>8s} {'after':>8s} {'after trim':>11s}  (MiB)")
    runs = [run(args.side, args.images, args.threads) for _ in range(args.repeats)]
    med = {k: statistics.median(r[k] for r in runs) for k in runs[0]}
    print(f"{med['before']:8.0f} {med['peak']:8.0f} {med['after']:8.0f} {med['after_trim']:11.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
