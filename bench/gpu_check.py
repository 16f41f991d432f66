"""GPU check: full-resolution training steps/s for both trainers and two-model ensemble
inference in images/s at native resolution, as figures a note can quote.

Run it through ``bench/gpu_check.sh`` (which checks CUDA and bounds the time), or
directly; ``--cpu-smoke`` runs every stage at toy sizes on the CPU to prove the script
works where no GPU is lent. Every stage is bounded by ``--steps`` / ``--images``; the
defaults fit in a few minutes on one H100.

Stages (random weights: speed does not depend on them):

1. SeaFeats training at native resolution (whole 4624x2600 images, ``patch_size``
   None), timed per batch through the trainer's own progress callback;
2. SeaCLIP training on native-size cells (578x520 px patches, batches of 32);
3. ensemble inference (a SeaFeats bundle on the whole-image path plus a SeaCLIP bundle
   on the per-patch path): (a) the service's ``Predictor`` on decoded photos, one photo
   at a time, and (b) the same two networks on batches of uint8 images already on the
   device, which is the ceiling the GPU itself sets; and JPEG decode rates.
"""

from __future__ import annotations

import argparse
import io
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from PIL import Image

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from ml.bundle import load_bundle, new_bundle, save_bundle  # noqa: E402
from ml.device import cpu_model  # noqa: E402
from ml.ensemble import ensemble_logits  # noqa: E402
from ml.imageio import load_image  # noqa: E402
from ml.inference_plan import candidate_variants  # noqa: E402
from ml.labels import CellLabel, write_cell_labels  # noqa: E402
from ml.predictor import InferenceNetwork, Predictor  # noqa: E402
from ml.training.progress import Progress  # noqa: E402
from ml.training.seaclip import train_seaclip  # noqa: E402
from ml.training.seafeats import train_seafeats  # noqa: E402

CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]
ROWS, COLS = 5, 8
GOAL_IMAGES_PER_S = 200.0  # 5x the paper's 40 images/s on an A100


def say(text: str) -> None:
    print(text, flush=True)


class StepTimer:
    """A progress callback that records the wall time of every training batch."""

    def __init__(self, stage: str, device: torch.device) -> None:
        self.stage, self.device = stage, device
        self.times: list[float] = []
        self.last: float | None = None

    def __call__(self, progress: Progress) -> None:
        if progress.stage != self.stage or progress.loss is None or progress.steps <= 1:
            self.last = None  # epoch reports and other stages reset the clock
            return
        if self.device.type == "cuda":
            torch.cuda.synchronize()
        now = time.perf_counter()
        if self.last is not None:
            self.times.append(now - self.last)
        self.last = now

    def line(self, what: str, items_per_step: int, unit: str) -> str:
        if not self.times:
            return f"{what}: no timed steps (increase --images)"
        median = statistics.median(self.times)
        return (
            f"{what}: {1 / median:.2f} steps/s = {items_per_step / median:.1f} {unit}/s "
            f"(median of {len(self.times)} steps, {median * 1000:.0f} ms/step)"
        )


def peak_memory(device: torch.device) -> str:
    if device.type != "cuda":
        return ""
    peak = torch.cuda.max_memory_allocated(device) / 2**30
    torch.cuda.reset_peak_memory_stats(device)
    return f"; peak GPU memory {peak:.1f} GiB"


def write_survey(work: Path, images: int, width: int, height: int) -> tuple[Path, Path]:
    """``images`` photos in class folders and a cells CSV (each cell its folder's class).

    The labels are arbitrary (speed does not depend on them); the photos are JPEGs of
    the native size, made fast enough for a bounded check.
    """
    root = work / "survey"
    labels: list[CellLabel] = []
    for index in range(images):
        name = CLASSES[index % len(CLASSES)]
        (root / name).mkdir(parents=True, exist_ok=True)
        key = f"{name}/img_{index:03d}.jpg"
        (root / key).write_bytes(photo_jpeg(width, height, index))
        labels.extend(CellLabel(key, r, c, name) for r in range(ROWS) for c in range(COLS))
    return root, write_cell_labels(work / "cells.csv", labels)


def train_stages(args: argparse.Namespace, work: Path, device: torch.device) -> None:
    cell_w, cell_h = args.width // COLS, args.height // ROWS
    root, cells_csv = write_survey(work, args.train_images, args.width, args.height)
    common: dict[str, Any] = {"rows": ROWS, "cols": COLS, "epochs": 1, "device": str(device)}
    timer = StepTimer("seafeats", device)
    started = time.perf_counter()
    train_seafeats(
        root,
        out=work / "seafeats.pt",
        patch_size=None,
        batch_size=args.seafeats_batch,
        progress=timer,
        label_features="whole",
        **common,
    )
    say(
        timer.line(
            f"SeaFeats training, whole {args.width}x{args.height} images, "
            f"batch {args.seafeats_batch}",
            args.seafeats_batch,
            "images",
        )
        + f"; whole epoch incl. load and templates {time.perf_counter() - started:.1f} s"
        + peak_memory(device)
    )
    patch = min(cell_w, cell_h)
    timer = StepTimer("seaclip", device)
    train_seaclip(
        root,
        pseudo_labels=cells_csv,
        out=work / "seaclip.pt",
        patch_size=patch,
        batch_size=args.seaclip_batch,
        progress=timer,
        **common,
    )
    say(
        timer.line(
            f"SeaCLIP training, {patch} px cells, batch {args.seaclip_batch}",
            args.seaclip_batch,
            "patches",
        )
        + peak_memory(device)
    )


def photo_jpeg(width: int, height: int, variant: int) -> bytes:
    """A photo-like JPEG of the native size (the sample photo when present)."""
    found = [
        folder / "shared" / "data" / "luderick-example.jpg"
        for folder in (REPO_ROOT, REPO_ROOT.parent)
    ]
    sample = next((path for path in found if path.is_file()), None)
    if sample is not None:
        with Image.open(sample) as source:
            image = source.convert("RGB").resize((width, height), Image.Resampling.BILINEAR)
    else:
        noise = torch.randint(0, 256, (height // 8, width // 8, 3), dtype=torch.uint8).numpy()
        image = Image.fromarray(noise).resize((width, height), Image.Resampling.BICUBIC)
    if variant % 2:
        image = image.transpose(Image.Transpose.FLIP_LEFT_RIGHT)
    buffer = io.BytesIO()
    image.save(buffer, format="JPEG", quality=92)
    return buffer.getvalue()


def timed_rate(fn: Callable[[], object], count: int, device: torch.device, runs: int) -> float:
    """Items per second: ``count`` items per call, median of ``runs`` calls after a warm-up."""
    fn()
    times = []
    for _ in range(runs):
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return count / statistics.median(times)


def inference_stage(args: argparse.Namespace, work: Path, device: torch.device) -> None:
    paths = []
    for kind in ("seafeats", "seaclip"):
        bundle = new_bundle(kind, CLASSES, rows=ROWS, cols=COLS, patch_size=None)
        paths.append(work / f"{kind}-random.pt")
        save_bundle(bundle, paths[-1])
    bundles = [load_bundle(p) for p in paths]
    jpegs = [photo_jpeg(args.width, args.height, i) for i in range(min(args.images, 4))]
    decode = timed_rate(lambda: [load_image(j) for j in jpegs], len(jpegs), device, 3)
    say(
        f"JPEG decode {args.width}x{args.height} with Pillow, one CPU thread: {decode:.1f} images/s"
    )
    if device.type == "cuda":
        from torchvision.io import decode_jpeg

        data = [torch.frombuffer(bytearray(j), dtype=torch.uint8) for j in jpegs]
        gpu_decode = timed_rate(lambda: decode_jpeg(data, device=device), len(data), device, 3)
        say(f"JPEG decode on the GPU (nvjpeg, batch {len(data)}): {gpu_decode:.1f} images/s")

    for compile in (False, True) if device.type == "cuda" and not args.no_compile else (False,):
        predictor = Predictor(
            bundles,
            device=device,
            patch_size=None,
            compile=compile,
            plan_cache=work / "plans.json",  # measure here, not a cached choice
        )
        loaded = [predictor.load(j) for j in jpegs]

        def predict_all(predictor: Predictor = predictor, loaded: list[Any] = loaded) -> None:
            for image in loaded:
                predictor.predict(image)

        rate = timed_rate(predict_all, len(loaded), device, args.runs)
        say(
            f"(a) Predictor, two models, native resolution, decoded photos, "
            f"ran {'/'.join(sorted(predictor.variants_used()))}, compile={compile}: "
            f"{rate:.1f} images/s" + peak_memory(device)
        )

    # (b) the networks alone on batches already on the device: the GPU's ceiling, for
    # each precision and layout the Predictor would measure on this device.
    batch = torch.randint(
        0, 256, (args.batch, 3, args.height, args.width), dtype=torch.uint8, device=device
    )
    cell_h, cell_w = args.height // ROWS, args.width // COLS
    for variant in candidate_variants("auto", device):
        networks = [
            InferenceNetwork(b, path=b.meta.inference_path, rows=ROWS, cols=COLS, variant=variant)
            .to(device)
            .eval()
            for b in bundles
        ]

        def both(networks: list[InferenceNetwork] = networks) -> None:
            with torch.inference_mode():
                whole = networks[0](batch)
                cells = batch.unfold(2, cell_h, cell_h).unfold(3, cell_w, cell_w)
                cells = cells.permute(0, 2, 3, 1, 4, 5).reshape(-1, 3, cell_h, cell_w)
                ensemble_logits([whole, networks[1](cells)])

        rate = timed_rate(both, args.batch, device, args.runs)
        verdict = "meets" if rate >= GOAL_IMAGES_PER_S else "misses"
        say(
            f"(b) two networks on uint8 batches of {args.batch} on the device, "
            f"{variant.name}: {rate:.1f} images/s "
            f"({verdict} the goal of {GOAL_IMAGES_PER_S:.0f})" + peak_memory(device)
        )


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cpu-smoke", action="store_true", help="toy sizes on the CPU")
    parser.add_argument("--width", type=int, default=4624)
    parser.add_argument("--height", type=int, default=2600)
    parser.add_argument("--train-images", type=int, default=12, help="images per training run")
    parser.add_argument("--seafeats-batch", type=int, default=3)
    parser.add_argument("--seaclip-batch", type=int, default=32)
    parser.add_argument("--images", type=int, default=4, help="photos for stage (a)")
    parser.add_argument("--batch", type=int, default=16, help="images per batch in stage (b)")
    parser.add_argument("--runs", type=int, default=5, help="timed repetitions per rate")
    parser.add_argument("--no-compile", action="store_true", help="skip torch.compile in (a)")
    parser.add_argument("--skip-training", action="store_true")
    args = parser.parse_args(argv)
    if args.cpu_smoke:
        args.width, args.height = 8 * 64, 5 * 64
        args.train_images, args.seafeats_batch, args.seaclip_batch = 4, 2, 8
        args.images, args.batch, args.runs = 2, 2, 2
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.cpu_smoke:
        device = torch.device("cpu")
        torch.set_num_threads(1)  # a smoke run on a shared machine: one core is plenty
    elif not torch.cuda.is_available():
        say("no CUDA device visible to torch: run with --cpu-smoke to test the script itself")
        return 2
    else:
        device = torch.device("cuda")
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_model()
    say(
        f"gpu_check on {name} (torch {torch.__version__}, CUDA {torch.version.cuda}); "
        f"images {args.width}x{args.height}, grid {ROWS}x{COLS}; host CPU {cpu_model()}"
    )
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="seagrass-gpu-check-") as tmp:
        work = Path(tmp)
        if not args.skip_training:
            train_stages(args, work, device)
        inference_stage(args, work, device)
    say(f"gpu_check done in {time.perf_counter() - started:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
