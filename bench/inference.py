"""Inference benchmark: the reference implementation's way against ``ml.predict``.

Run ``.venv/bin/python bench/inference.py`` (``--quick`` for a short run). In one
process, on the same 2600x4624 JPEG and the same random weights of two models (a
SeaFeats bundle on the whole-image path, a SeaCLIP bundle on the per-patch path, 4
classes, 5 x 8 grid), it times:

(a) the reference way: each of the 40 patches alone as a batch of one, fp32,
    ``torch.no_grad()``, native resolution, first one model then the other;
(b) ``Predictor`` at the same native resolution (each bundle on its own path, bf16
    where the hardware has it, compiled);
(c) ``Predictor`` at reduced resolution for CPU use.

and prints medians, the (a)/(b) ratio, the accuracy of (b) against the same path in
plain fp32, peak memory, and achieved GFLOP/s next to the machine's own matmul rate.
Timings include decoding the JPEG. Not a test: nothing here asserts.
"""

from __future__ import annotations

import argparse
import copy
import io
import os
import resource
import statistics
import sys
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch.utils.flop_counter import FlopCounterMode

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from ml.bundle import ModelBundle, new_bundle  # noqa: E402
from ml.device import cpu_has_fast_bf16, pick_device  # noqa: E402
from ml.ensemble import ensemble_logits  # noqa: E402
from ml.grid import grid_cells  # noqa: E402
from ml.predict import Predictor  # noqa: E402

CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]
ROWS, COLS = 5, 8
WIDTH, HEIGHT = 4624, 2600
DEFAULT_PHOTO = REPO_ROOT.parent / "shared" / "data" / "luderick-example.jpg"


def peak_rss_mib() -> float:
    # ru_maxrss is in KiB on Linux: the process's peak resident set so far.
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def timed(fn: Callable[[], object], runs: int) -> list[float]:
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return times


def fmt_times(times: list[float]) -> str:
    return (
        f"median {statistics.median(times):7.3f} s  (n={len(times)}, "
        f"min {min(times):.3f}, max {max(times):.3f})"
    )


def make_image(photo: Path, variant: int = 0) -> bytes:
    """The sample photo upscaled to 4624x2600 as JPEG bytes (variants: flips and crops).

    Kept in memory rather than in /tmp, so nothing can remove it mid-run; decoding from
    bytes costs the same as from a cached file.
    """
    with Image.open(photo) as source:
        image = source.convert("RGB")
    if variant % 2 == 1:
        image = image.transpose(Image.Transpose.FLIP_LEFT_RIGHT)
    if variant >= 2:
        w, h = image.size
        shift = variant * 23
        image = image.crop((shift, shift // 2, w - shift // 3, h - shift // 4))
    image = image.resize((WIDTH, HEIGHT), Image.Resampling.BICUBIC)
    buffer = io.BytesIO()
    image.save(buffer, format="JPEG", quality=92)
    return buffer.getvalue()


def matmul_gflops(dtype: torch.dtype, device: torch.device, n: int, runs: int) -> float:
    a = torch.randn(n, n, device=device).to(dtype)
    b = torch.randn(n, n, device=device).to(dtype)
    torch.mm(a, b)
    _sync(device)
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        torch.mm(a, b)
        _sync(device)
        times.append(time.perf_counter() - start)
    return 2 * n**3 / statistics.median(times) / 1e9


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def count_flops(bundle: ModelBundle, path: str) -> int:
    """FLOPs of one image at native resolution on ``path`` (counted on the meta device)."""
    model = copy.deepcopy(bundle.model).to("meta").eval()
    counter = FlopCounterMode(display=False)
    with counter, torch.no_grad():
        if path == "whole":
            model.forward_grid(torch.empty(1, 3, HEIGHT, WIDTH, device="meta"), ROWS, COLS)
        else:
            model(torch.empty(ROWS * COLS, 3, HEIGHT // ROWS, WIDTH // COLS, device="meta"))
    return int(counter.get_total_flops())


def reference_predict(jpeg: bytes, bundles: list[ModelBundle]) -> torch.Tensor:
    """The reference way: decode, then every patch alone through each model, fp32."""
    with Image.open(io.BytesIO(jpeg)) as source:
        image = source.convert("RGB")
    cells = grid_cells(image.width, image.height, ROWS, COLS)
    logits = []
    with torch.no_grad():
        for bundle in bundles:
            mean = torch.tensor(bundle.meta.mean).view(3, 1, 1)
            std = torch.tensor(bundle.meta.std).view(3, 1, 1)
            rows = []
            for cell in cells:
                crop = np.asarray(image.crop(cell.box()), dtype=np.float32) / 255.0
                x = (torch.from_numpy(crop).permute(2, 0, 1) - mean) / std
                rows.append(bundle.model(x[None]))
            logits.append(torch.cat(rows))
    return ensemble_logits(logits)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer runs and images")
    parser.add_argument("--runs", type=int, default=None, help="timed runs per setting")
    parser.add_argument("--ref-runs", type=int, default=None, help="runs of (a) (slow)")
    parser.add_argument(
        "--accuracy-images", type=int, default=None, help="images (x40 patches) for accuracy"
    )
    parser.add_argument("--photo", type=Path, default=DEFAULT_PHOTO)
    parser.add_argument("--device", default=None)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    runs = args.runs or (2 if args.quick else 5)
    accuracy_images = args.accuracy_images or (1 if args.quick else 5)
    device = pick_device(args.device)
    started = time.perf_counter()

    print("== environment")
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, device {device}")
    print(f"cpu has bf16 units: {cpu_has_fast_bf16()}; load average {os.getloadavg()}")
    if device.type == "cuda":
        print(f"gpu {torch.cuda.get_device_name(device)}")

    images = [make_image(args.photo, variant=k) for k in range(accuracy_images)]
    jpeg = images[0]  # JPEG bytes
    print(f"image {WIDTH}x{HEIGHT} from {args.photo}, {len(jpeg) / 1e6:.1f} MB JPEG")

    torch.manual_seed(args.seed)
    seafeats = new_bundle("seafeats", CLASSES, rows=ROWS, cols=COLS, patch_size=None)
    seaclip = new_bundle("seaclip", CLASSES, rows=ROWS, cols=COLS, patch_size=None)
    bundles = [seafeats, seaclip]
    for bundle in bundles:
        bundle.model.eval()
    print(
        "models: seafeats (whole-image path), seaclip (per-patch path), random init, "
        f"{len(CLASSES)} classes, {ROWS}x{COLS} grid, native resolution"
    )

    print("\n== machine matmul rate (4096x4096)")
    mm_runs = 3 if args.quick else 5
    fp32_rate = matmul_gflops(torch.float32, device, 4096, mm_runs)
    bf16_rate = matmul_gflops(torch.bfloat16, device, 4096, mm_runs)
    print(f"fp32 {fp32_rate:8.0f} GFLOP/s   bf16 {bf16_rate:8.0f} GFLOP/s")

    flops_ours = count_flops(seafeats, "whole") + count_flops(seaclip, "patch")
    flops_ref = count_flops(seafeats, "patch") + count_flops(seaclip, "patch")
    print(
        f"model FLOPs per image: ours {flops_ours / 1e9:.0f} G, reference {flops_ref / 1e9:.0f} G"
    )

    print("\n== (a) reference: 40 patches one at a time, fp32, no_grad, both models")
    warm = torch.zeros(1, 3, HEIGHT // ROWS, WIDTH // COLS)
    with torch.no_grad():
        for bundle in bundles:  # warm-up (allocator, oneDNN kernels) on one patch
            bundle.model(warm)
    ref_runs = args.ref_runs or runs
    ref_times = timed(lambda: reference_predict(jpeg, bundles), ref_runs)
    print(f"(a) {fmt_times(ref_times)}   peak RSS so far {peak_rss_mib():.0f} MiB")
    print(f"    {flops_ref / statistics.median(ref_times) / 1e9:.0f} GFLOP/s")

    print("\n== (b) Predictor, native resolution, each model on its own path")
    fast = Predictor(bundles, device=device, patch_size=None, precision="auto", compile=True)
    print(f"    {fast.describe()}")
    start = time.perf_counter()
    fast.predict(jpeg)
    print(f"    first call (compiles both models): {time.perf_counter() - start:.1f} s")
    fast_times = timed(lambda: fast.predict(jpeg), runs)
    loaded = fast.load(jpeg)
    compute_times = timed(lambda: fast.model_logits(loaded), runs)
    b_median = statistics.median(fast_times)
    # Other processes may share the CPU: re-measure the matmul rate right next to (b).
    bf16_rate_b = matmul_gflops(torch.bfloat16, device, 4096, mm_runs)
    print(f"    bf16 matmul re-measured next to (b): {bf16_rate_b:.0f} GFLOP/s")
    # The higher of the two measurements gives the stricter (lower) percentage.
    bf16_rate = max(bf16_rate, bf16_rate_b)
    print(f"(b) {fmt_times(fast_times)}   (decode + preprocessing + both models)")
    print(f"    models only: {fmt_times(compute_times)}")
    achieved = flops_ours / statistics.median(compute_times) / 1e9
    print(
        f"    achieved {achieved:.0f} GFLOP/s on the models "
        f"({flops_ours / b_median / 1e9:.0f} end to end) = "
        f"{100 * achieved / bf16_rate:.0f}% of bf16 matmul, "
        f"{100 * achieved / fp32_rate:.0f}% of fp32 matmul"
    )
    print(f"    peak RSS so far {peak_rss_mib():.0f} MiB")
    ratio = statistics.median(ref_times) / b_median
    print(f"(a)/(b) = {ratio:.1f}x")

    eager = Predictor(bundles, device=device, patch_size=None, precision="auto", compile=False)
    eager.predict(jpeg)
    eager_times = timed(lambda: eager.predict(jpeg), runs)
    print(f"(b') same, not compiled: {fmt_times(eager_times)}")

    print(f"\n== accuracy of (b) against the same paths in plain fp32 ({len(images)} images)")
    plain = Predictor(bundles, device=device, patch_size=None, precision="fp32", compile=False)
    diffs, agree, total = [], 0, 0
    plain_times = []
    margins, flips = [], []
    for path in images:
        t0 = time.perf_counter()
        ref = plain.predict(path)
        plain_times.append(time.perf_counter() - t0)
        ours = fast.predict(path)
        diffs.append(float(np.abs(ours.probs - ref.probs).max()))
        same = ours.labels == ref.labels
        agree += int(same.sum())
        total += len(ref.labels)
        top2 = np.sort(ref.probs, axis=1)[:, -2:]
        margin = top2[:, 1] - top2[:, 0]
        margins.extend(margin.tolist())
        flips.extend(margin[~same].tolist())
    print(f"plain fp32 same path: {fmt_times(plain_times)}")
    print(
        f"max |ensemble prob difference| = {max(diffs):.4f} (per image: "
        + ", ".join(f"{d:.4f}" for d in diffs)
        + ")"
    )
    print(f"same argmax on {agree}/{total} patches = {100 * agree / total:.2f}%")
    # Random weights give many near-ties; a flip where fp32's top two classes are
    # closer than the precision error is a tie, not a wrong answer.
    tie = 2 * max(diffs)
    ties = sum(m < tie for m in margins)
    decisive_flips = sum(m >= tie for m in flips)
    print(
        f"fp32 top-2 margin: median {statistics.median(margins):.4f}, "
        f"{ties} patches below {tie:.4f} (2x max diff); flipped patches' margins: "
        + (", ".join(f"{m:.4f}" for m in flips) or "none")
    )
    decisive = total - ties
    print(
        f"same argmax on decisive patches (margin >= {tie:.4f}): "
        f"{decisive - decisive_flips}/{decisive}"
    )
    if device.type == "cuda":
        print(f"cuda max memory allocated {torch.cuda.max_memory_allocated() / 2**20:.0f} MiB")

    print("\n== (c) reduced resolution for CPU use (JPEG draft decode)")
    for size in (224, 128):
        for compiled in (False, True):
            small = Predictor(
                bundles, device=device, patch_size=size, precision="auto", compile=compiled
            )
            start = time.perf_counter()
            small.predict(jpeg)
            first = time.perf_counter() - start
            times = timed(partial(small.predict, jpeg), runs)
            label = "compiled" if compiled else "eager   "
            print(
                f"(c) patch {size} px, {label}: {fmt_times(times)}  first call {first:.1f} s"
                f"  -> (a)/(c) = {statistics.median(ref_times) / statistics.median(times):.0f}x"
            )

    print("\n== summary")
    print(f"(a) reference          {statistics.median(ref_times):7.3f} s/image")
    print(
        f"(b) ours, native       {b_median:7.3f} s/image   (a)/(b) = {ratio:.1f}x  (target >= 5x)"
    )
    print(f"max |prob diff| vs fp32 {max(diffs):.4f}  (target <= 0.02)")
    print(f"same argmax            {100 * agree / total:.2f}%  (target >= 99.5%)")
    print(
        f"  excluding near-ties  {decisive - decisive_flips}/{decisive} "
        f"({ties} of {total} patches have fp32 top-2 margin < {tie:.4f})"
    )
    print(
        f"achieved               {achieved:.0f} GFLOP/s = {100 * achieved / bf16_rate:.0f}% of "
        f"bf16 matmul {bf16_rate:.0f} GFLOP/s (target >= 50%)"
    )
    print(f"peak RSS               {peak_rss_mib():.0f} MiB")
    print(
        f"bench wall time        {time.perf_counter() - started:.0f} s; "
        f"load average {os.getloadavg()}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
