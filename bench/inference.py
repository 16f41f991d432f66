"""Inference benchmark: the reference loop, the Predictor, and which resolution to serve.

Run ``.venv/bin/python bench/inference.py`` (``--precision fp32`` forces fp32 even where
the CPU has bf16 units; ``--quick`` for a smoke run). It finishes in under 10 minutes
on any CPU: bf16 is only measured where the CPU has bf16 units (elsewhere it is
emulated and one large matmul can take minutes), every matmul probe grows only while
a call stays short, and optional sections are skipped, saying so, when the run's time
budget (``--budget-s``) would not allow them; ``--sections`` runs a subset. In one
process it prints:

1. the CPU (or GPU) model, threads, load average, and the fp32 (and bf16) matmul rate;
2. (a) the reference way: each of the 40 patches of a 4624x2600 JPEG alone as a batch
   of one, fp32, ``torch.no_grad()``, native resolution, two random-init models (a
   SeaFeats bundle on the whole-image path, a SeaCLIP bundle on the per-patch path);
3. (b) ``Predictor`` at the same native resolution: the variant (precision and layout)
   each path ran in, the ratio (a)/(b), and the achieved GFLOP/s as a share of the
   matmul rate of the precision it used, per run against a matmul timed right after
   it (and against the rate measured at the start); then the same for SeaFeats on
   EfficientNet-Lite0 (depthwise convolutions, counted per group);
4. the resolution question, on photographic composites (``bench/photographic.py``):
   a SeaFeats trained for a bounded time at 64 px cells, its F1 on test images with
   192 px cells and its seconds per 4624x2600 photo at the trained size, at 2x and at
   native resolution; the default is the fastest size within 0.5 F1 of the best;
5. the two-model ensemble at that default size, eager and compiled (compile time too),
   and int8 (PyTorch x86 quantization) measured against its gate: faster, same argmax
   on >= 99 % of patches, ensemble probabilities within 0.02 of fp32.

Timings include decoding the JPEG. Not a test: nothing here asserts.
"""

from __future__ import annotations

import argparse
import copy
import io
import math
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch.utils.flop_counter import FlopCounterMode

REPO_ROOT = Path(__file__).resolve().parents[1]
if str(REPO_ROOT) not in sys.path:
    sys.path.insert(0, str(REPO_ROOT))

from bench.photographic import make_photographic_survey  # noqa: E402
from ml.bundle import ModelBundle, new_bundle  # noqa: E402
from ml.device import autocast_dtype, cpu_has_fast_bf16, device_name, pick_device  # noqa: E402
from ml.ensemble import ensemble_logits  # noqa: E402
from ml.evaluate import score_images  # noqa: E402
from ml.grid import grid_cells  # noqa: E402
from ml.imageio import load_image  # noqa: E402
from ml.inference_plan import PlanCache, Variant  # noqa: E402
from ml.models import PatchClassifier  # noqa: E402
from ml.options import DEFAULT_BACKBONE  # noqa: E402
from ml.predictor import InferenceNetwork, Predictor, pixels_to_tensor, whole_image_pixels  # noqa: E402
from ml.quantize import Int8Gate, Int8Unsupported, int8_gate, quantize_network  # noqa: E402
from ml.training.seafeats import train_seafeats  # noqa: E402

CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]
ROWS, COLS = 5, 8
WIDTH, HEIGHT = 4624, 2600
TRAIN_CELL_PX, TEST_CELL_PX = 64, 192
F1_TOLERANCE = 0.5  # points: a size this close to the best F1 counts as as good
# native: (a) and (b); backbone: (b) for EfficientNet-Lite0; resolution: sizes, ensemble,
# int8; flips: the default ensemble with and without test-time flips
SECTIONS = ("native", "backbone", "resolution", "flips")
DEFAULT_PHOTO = REPO_ROOT.parent / "shared" / "data" / "luderick-example.jpg"


class Budget:
    """The run's wall-time budget: optional sections ask before they start."""

    def __init__(self, seconds: float) -> None:
        self.started = time.perf_counter()
        self.seconds = seconds

    def elapsed(self) -> float:
        return time.perf_counter() - self.started

    def allows(self, needed_s: float, what: str) -> bool:
        left = self.seconds - self.elapsed()
        if needed_s <= left:
            return True
        print(f"    skipped {what}: needs ~{needed_s:.0f} s, {max(left, 0):.0f} s of budget left")
        return False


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


def make_image(photo: Path) -> bytes:
    """The sample photo upscaled to 4624x2600 as JPEG bytes (kept in memory)."""
    with Image.open(photo) as source:
        image = source.convert("RGB").resize((WIDTH, HEIGHT), Image.Resampling.BICUBIC)
    buffer = io.BytesIO()
    image.save(buffer, format="JPEG", quality=92)
    return buffer.getvalue()


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def matmul_gflops(dtype: torch.dtype, device: torch.device, max_call_s: float = 0.3) -> float:
    """Best square-matmul rate, growing n from 256 while one call stays under max_call_s.

    Bounded on any CPU: where ``dtype`` is emulated the first small sizes are already
    slow and growth stops there.
    """
    best, n = 0.0, 256
    while n <= 4096:
        a = torch.randn(n, n, device=device).to(dtype)
        b = torch.randn(n, n, device=device).to(dtype)
        torch.mm(a, b)
        _sync(device)
        times = []
        for _ in range(3):
            start = time.perf_counter()
            torch.mm(a, b)
            _sync(device)
            times.append(time.perf_counter() - start)
        best = max(best, 2 * n**3 / min(times) / 1e9)
        if max(times) > max_call_s:
            break
        n *= 2
    return best


# The matmul probed beside each timed model run: big enough for full-rate kernels, short
# enough (tens of ms) to sit between runs without moving the load it measures.
PAIRED_MATMUL_N = 1024


def matmul_rate_at(dtype: torch.dtype, device: torch.device, n: int = PAIRED_MATMUL_N) -> float:
    """GFLOP/s of the best of three n x n matmuls right now."""
    a = torch.randn(n, n, device=device).to(dtype)
    b = torch.randn(n, n, device=device).to(dtype)
    best = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        torch.mm(a, b)
        _sync(device)
        best = min(best, time.perf_counter() - start)
    return 2 * n**3 / best / 1e9


@dataclass
class Paired:
    """Model run times, each with the matmul rate measured right after it.

    On a shared machine the load moves between a rate measured once and the runs it
    is compared with; a share taken per pair compares like with like.
    """

    seconds: list[float]
    rates: list[float]

    def shares(self, flops: float) -> list[float]:
        return [flops / s / 1e9 / r for s, r in zip(self.seconds, self.rates, strict=True)]


def timed_paired(
    fn: Callable[[], object], runs: int, dtype: torch.dtype, device: torch.device
) -> Paired:
    seconds, rates = [], []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        _sync(device)
        seconds.append(time.perf_counter() - start)
        rates.append(matmul_rate_at(dtype, device))
    return Paired(seconds, rates)


def count_flops(bundle: ModelBundle, path: str, width: int, height: int) -> int:
    """FLOPs of one image on ``path`` at width x height (counted on the meta device)."""
    model = copy.deepcopy(bundle.model).to("meta").eval()
    counter = FlopCounterMode(display=False)
    with counter, torch.no_grad():
        if path == "whole":
            model.forward_grid(torch.empty(1, 3, height, width, device="meta"), ROWS, COLS)
        else:
            cells = torch.empty(ROWS * COLS, 3, height // ROWS, width // COLS, device="meta")
            model(cells)
    return int(counter.get_total_flops())


def reference_predict(jpeg: bytes, bundles: list[ModelBundle], patches: int) -> torch.Tensor:
    """The reference way: decode, then each of the first ``patches`` patches alone through
    each model, fp32 (all 40 unless a slow CPU needs the run shortened)."""
    with Image.open(io.BytesIO(jpeg)) as source:
        image = source.convert("RGB")
    cells = grid_cells(image.width, image.height, ROWS, COLS)[:patches]
    logits = []
    with torch.no_grad():
        for bundle in bundles:
            mean = torch.tensor(bundle.meta.mean).view(3, 1, 1)
            std = torch.tensor(bundle.meta.std).view(3, 1, 1)
            rows = []
            for cell in cells:
                crop = np.asarray(image.crop(cell.box()), dtype=np.float32) / 255.0
                # contiguous CHW, as torchvision's ToTensor gives the reference code
                x = (torch.from_numpy(crop).permute(2, 0, 1).contiguous() - mean) / std
                rows.append(bundle.model(x[None]))
            logits.append(torch.cat(rows))
    return ensemble_logits(logits)


def runs_within(call_s: float, wanted: int, seconds: float) -> int:
    """How many of ``wanted`` timed runs of a ``call_s`` call fit in ``seconds`` (>= 1)."""
    return max(1, min(wanted, int(seconds / max(call_s, 1e-9))))


def ran_in(predictor: Predictor) -> str:
    return ", ".join(sorted(predictor.variants_used())) or "nothing yet"


@dataclass
class Rates:
    fp32: float
    bf16: float | None

    def of(self, predictor: Predictor) -> tuple[str, float]:
        """The matmul rate of the precision the predictor ran in (bf16 if any path did)."""
        if any(name.startswith("bf16") for name in predictor.variants_used()) and self.bf16:
            return "bf16", self.bf16
        return "fp32", self.fp32


def measure_rates(device: torch.device) -> Rates:
    fp32 = matmul_gflops(torch.float32, device)
    has_units = device.type == "cuda" or cpu_has_fast_bf16()
    bf16 = matmul_gflops(torch.bfloat16, device) if has_units else None
    shown = f"{bf16:8.0f} GFLOP/s" if bf16 else "not measured: no bf16 units (emulated)"
    print(f"fp32 {fp32:8.0f} GFLOP/s   bf16 {shown}")
    return Rates(fp32, bf16)


@dataclass
class NativeResult:
    reference_s: float
    predictor_s: float
    share: float  # of the matmul rate of the precision ``used``
    used: str


def section_reference_and_native(
    args: argparse.Namespace, device: torch.device, jpeg: bytes, rates: Rates, budget: Budget
) -> NativeResult:
    torch.manual_seed(args.seed)
    bundles = [
        new_bundle("seafeats", CLASSES, rows=ROWS, cols=COLS, patch_size=None),
        new_bundle("seaclip", CLASSES, rows=ROWS, cols=COLS, patch_size=None),
    ]
    for bundle in bundles:
        bundle.model.eval()
    flops_ours = count_flops(bundles[0], "whole", WIDTH, HEIGHT) + count_flops(
        bundles[1], "patch", WIDTH, HEIGHT
    )
    flops_ref = sum(count_flops(b, "patch", WIDTH, HEIGHT) for b in bundles)
    print(
        f"models: seafeats (whole-image path) + seaclip (per-patch path), random init; "
        f"FLOPs per photo: ours {flops_ours / 1e9:.0f} G, reference {flops_ref / 1e9:.0f} G"
    )

    print("\n== (a) reference: 40 patches one at a time, fp32, no_grad, both models")
    patch = torch.zeros(1, 3, HEIGHT // ROWS, WIDTH // COLS)
    with torch.no_grad():
        for bundle in bundles:  # warm-up (allocator, oneDNN kernels) on one patch
            bundle.model(patch)
        start = time.perf_counter()
        bundles[0].model(patch)
        per_patch = time.perf_counter() - start
    # (a) may take at most a fifth of the budget: a slow CPU times fewer patches.
    share = budget.seconds / 5 / args.ref_runs
    patches = max(4, min(ROWS * COLS, int(share / (2 * per_patch))))
    ref_times = timed(partial(reference_predict, jpeg, bundles, patches), args.ref_runs)
    ref = statistics.median(ref_times) * ROWS * COLS / patches
    scaled = "" if patches == ROWS * COLS else f", timed on {patches} of 40 patches and scaled"
    print(
        f"(a) {fmt_times(ref_times)}   -> {ref:.3f} s per photo{scaled}; "
        f"{flops_ref / ref / 1e9:.0f} GFLOP/s (fp32)"
    )

    print(f"\n== (b) Predictor, native resolution, precision {args.precision!r}")
    fast, first = native_predictor(args, device, bundles, jpeg)
    print(
        f"    first call {first:.1f} s (measures the variants of "
        f"each path unless {args.plans.path} already knows this CPU and shape)"
    )
    print(f"    {fast.describe()}")
    # The first call ran each candidate variant once: a call takes about its share.
    runs = runs_within(first / len(fast.candidates), args.runs, budget.seconds / 10)
    fast_times = timed(lambda: fast.predict(jpeg), runs)
    b_median = statistics.median(fast_times)
    print(f"(b) {fmt_times(fast_times)}   (decode + preprocessing + both models)")
    used, share = report_share(fast, jpeg, flops_ours, runs, rates, device)
    print(f"(a)/(b) = {ref / b_median:.1f}x")
    if used != "fp32" and budget.allows(3 * b_median, "the bf16-vs-fp32 accuracy check"):
        plain = Predictor(bundles, device=device, patch_size=None, precision="fp32")
        ours, exact = fast.predict(jpeg), plain.predict(jpeg)
        print(
            f"    {used} vs fp32 on this photo: max |prob diff| "
            f"{np.abs(ours.probs - exact.probs).max():.4f}, same argmax "
            f"{int((ours.labels == exact.labels).sum())}/{len(exact.labels)}"
        )
    return NativeResult(reference_s=ref, predictor_s=b_median, share=share, used=used)


def native_predictor(
    args: argparse.Namespace, device: torch.device, bundles: list[ModelBundle], jpeg: bytes
) -> tuple[Predictor, float]:
    """A native-resolution Predictor after its first call (which measures its variants),
    and that call's seconds."""
    predictor = Predictor(
        bundles, device=device, patch_size=None, precision=args.precision, plan_cache=args.plans
    )
    start = time.perf_counter()
    predictor.predict(jpeg)
    return predictor, time.perf_counter() - start


def report_share(
    predictor: Predictor, jpeg: bytes, flops: int, runs: int, rates: Rates, device: torch.device
) -> tuple[str, float]:
    """Time the models alone and print their share of the matmul rate of the precision
    they ran in: per run against a matmul measured right after it (the median of those
    shares), and against the rate measured at the start."""
    loaded = predictor.load(jpeg)
    used, start_rate = rates.of(predictor)
    paired = timed_paired(
        lambda: predictor.model_logits(loaded),
        runs,
        torch.float32 if used == "fp32" else torch.bfloat16,
        device,
    )
    share = statistics.median(paired.shares(flops))
    achieved = flops / statistics.median(paired.seconds) / 1e9
    print(f"    models only: {fmt_times(paired.seconds)}")
    print(
        f"    ran in: {ran_in(predictor)}; achieved {achieved:.0f} GFLOP/s on the models = "
        f"{100 * share:.0f}% of the {used} matmul rate (median of per-run shares against "
        f"a {PAIRED_MATMUL_N}^3 matmul right after each run: "
        f"{', '.join(f'{r:.0f}' for r in paired.rates)} GFLOP/s); "
        f"{100 * achieved / start_rate:.0f}% of the {start_rate:.0f} GFLOP/s measured at the start"
    )
    return used, share


@dataclass
class BackboneResult:
    backbone: str
    seconds: float
    share: float
    used: str


def section_native_backbone(
    args: argparse.Namespace,
    device: torch.device,
    jpeg: bytes,
    rates: Rates,
    budget: Budget,
    native: NativeResult | None,
    backbone: str,
) -> BackboneResult | None:
    """SeaFeats on another backbone at native resolution: its share of the matmul rate."""
    print(f"\n== (b) again for SeaFeats on {backbone} alone, native resolution")
    # Its FLOPs are a fraction of ResNet-18's, its time need not be: a few of (b)'s calls.
    needed = 3 * native.predictor_s if native is not None else 0.0
    if not budget.allows(needed, f"the {backbone} measurement"):
        return None
    torch.manual_seed(args.seed)
    bundle = new_bundle(
        "seafeats", CLASSES, rows=ROWS, cols=COLS, patch_size=None, backbone=backbone
    )
    bundle.model.eval()
    flops = count_flops(bundle, "whole", WIDTH, HEIGHT)
    predictor, first = native_predictor(args, device, [bundle], jpeg)
    print(
        f"    FLOPs per photo {flops / 1e9:.0f} G (depthwise convolutions counted per "
        f"group); first call {first:.1f} s (measures the variants)"
    )
    runs = runs_within(first / len(predictor.candidates), args.runs, budget.seconds / 20)
    photo_s = statistics.median(timed(lambda: predictor.predict(jpeg), runs))
    print(f"    {photo_s:.3f} s per photo (decode + preprocessing + the model)")
    used, share = report_share(predictor, jpeg, flops, runs, rates, device)
    return BackboneResult(backbone, photo_s, share, used)


def train_budgeted(train_root: Path, out: Path, budget_s: float, max_epochs: int) -> ModelBundle:
    """SeaFeats at the service's settings, with as many epochs as fit in ``budget_s``.

    The epoch count comes from one timed training step of the same shape, so a slow
    CPU trains fewer epochs instead of running past the budget.
    """
    images = len(list(train_root.rglob("*.png")))
    model = PatchClassifier(len(CLASSES)).train()
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-4)
    batch = torch.randn(3, 3, ROWS * TRAIN_CELL_PX, COLS * TRAIN_CELL_PX)
    step_s = []
    for _ in range(2):  # the second step is the steady one
        start = time.perf_counter()
        optimiser.zero_grad()
        model.forward_grid(batch, ROWS, COLS).sum().backward()
        optimiser.step()
        step_s.append(time.perf_counter() - start)
    # Per epoch: the training steps, plus the template pass (forward only, about a third).
    epoch_s = math.ceil(images / 3) * step_s[-1] * (1 + 1 / 3) * 1.2
    epochs = max(1, min(max_epochs, int(budget_s / epoch_s)))
    print(
        f"    one training step {step_s[-1]:.2f} s -> ~{epoch_s:.0f} s per epoch; "
        f"{epochs} epochs fit in {budget_s:.0f} s"
    )
    start = time.perf_counter()
    bundle = train_seafeats(train_root, out=out, epochs=epochs, patch_size=TRAIN_CELL_PX)
    print(f"    trained {epochs} epochs in {time.perf_counter() - start:.0f} s")
    return bundle


@dataclass
class SizeResult:
    label: str
    patch_size: int | None
    f1: float
    seconds: float


def section_resolution(
    args: argparse.Namespace, device: torch.device, jpeg: bytes, work: Path, budget: Budget
) -> tuple[ModelBundle, SizeResult, tuple[Path, Path]]:
    print(f"\n== resolution: photographic composites, {ROWS}x{COLS} cells")
    train = make_photographic_survey(
        work / "train", images=args.train_images, seed=1, cell_px=96, classes=tuple(CLASSES)
    )
    test = make_photographic_survey(
        work / "test",
        images=args.test_images,
        seed=2,
        cell_px=TEST_CELL_PX,
        classes=tuple(CLASSES),
    )
    print(
        f"    {args.train_images} train images (96 px cells), {args.test_images} test "
        f"images ({TEST_CELL_PX} px cells); SeaFeats trained at {TRAIN_CELL_PX} px"
    )
    bundle = train_budgeted(train.root, work / "seafeats.pt", args.train_budget_s, args.epochs)
    results = []
    sizes: list[tuple[str, int | None]] = [
        (f"trained {TRAIN_CELL_PX} px", TRAIN_CELL_PX),
        (f"2x {2 * TRAIN_CELL_PX} px", 2 * TRAIN_CELL_PX),
        ("native", None),
    ]
    for label, size in sizes:
        predictor = Predictor(
            [bundle],
            device=device,
            patch_size=size,
            precision=args.precision,
            plan_cache=args.plans,
        )
        f1 = 100 * score_images(predictor, test.root, test.cells_csv).report().f1
        start = time.perf_counter()
        predictor.predict(jpeg)  # the photo's shape measures its plan once
        first = (time.perf_counter() - start) / len(predictor.candidates)
        runs = runs_within(first, args.runs, budget.seconds / 20)
        seconds = statistics.median(timed(partial(predictor.predict, jpeg), runs))
        results.append(SizeResult(label, size, f1, seconds))
        print(
            f"    {label:<14} F1 {f1:5.1f}   {seconds:7.3f} s per {WIDTH}x{HEIGHT} photo "
            f"(seafeats alone, ran in {ran_in(predictor)})"
        )
    best = max(result.f1 for result in results)
    good = [r for r in results if r.f1 >= best - F1_TOLERANCE]
    default = min(good, key=lambda r: r.seconds)
    print(
        f"    default: {default.label} (fastest within {F1_TOLERANCE} F1 of the best, "
        f"{best:.1f}); the service predicts at each bundle's own size unless told otherwise"
    )
    return bundle, default, (train.root, test.root)


def section_default(
    args: argparse.Namespace,
    device: torch.device,
    jpeg: bytes,
    trained: ModelBundle,
    default: SizeResult,
    roots: tuple[Path, Path],
    budget: Budget,
) -> tuple[float, Int8Gate | None]:
    size = default.patch_size
    print(f"\n== default resolution ({default.label}): two-model ensemble on the photo")
    torch.manual_seed(args.seed + 1)
    seaclip = new_bundle("seaclip", CLASSES, rows=ROWS, cols=COLS, patch_size=size)
    seaclip.model.eval()
    bundles = [trained, seaclip]
    eager = Predictor(
        bundles, device=device, patch_size=size, precision=args.precision, plan_cache=args.plans
    )
    eager.predict(jpeg)
    eager_s = statistics.median(timed(lambda: eager.predict(jpeg), args.runs))
    print(
        f"    eager    {eager_s:7.3f} s per photo (trained seafeats + random seaclip, "
        f"ran in {ran_in(eager)}); F1 of seafeats alone {default.f1:.1f}"
    )
    if budget.allows(150, "torch.compile at the default size"):
        compiled = Predictor(
            bundles,
            device=device,
            patch_size=size,
            precision=args.precision,
            compile=True,
            plan_cache=args.plans,
        )
        start = time.perf_counter()
        compiled.predict(jpeg)
        first = time.perf_counter() - start
        compiled_s = statistics.median(timed(lambda: compiled.predict(jpeg), args.runs))
        verdict = "pays" if compiled_s < 0.9 * eager_s else "does not pay"
        print(
            f"    compiled {compiled_s:7.3f} s per photo; first call {first:.1f} s "
            f"(compiling both models): {verdict}"
        )
    gate = None
    if device.type != "cpu":
        print("    int8: not measured (PyTorch's x86 quantization runs on CPUs only)")
    elif budget.allows(60, "the int8 measurement"):
        gate = section_int8(args, trained, size, jpeg, *roots)
    return eager_s, gate


def section_flips(
    args: argparse.Namespace, device: torch.device, jpeg: bytes
) -> tuple[float, float]:
    """Seconds per photo for the service's default ensemble (SeaFeats whole-image and
    SeaCLIP per cell, EfficientNet-Lite0 at the trained 64 px) in one pass and with
    test-time flips (three), measured alternately so load moves both alike."""
    print("\n== test-time flips: the default two-model ensemble at the trained cell size")
    torch.manual_seed(args.seed)
    bundles = [
        new_bundle(
            kind, CLASSES, rows=ROWS, cols=COLS, patch_size=TRAIN_CELL_PX, backbone=DEFAULT_BACKBONE
        )
        for kind in ("seafeats", "seaclip")
    ]
    predictors = {
        flips: Predictor(
            bundles, device=device, precision=args.precision, plan_cache=args.plans, flips=flips
        )
        for flips in (False, True)
    }
    times: dict[bool, list[float]] = {False: [], True: []}
    for predictor in predictors.values():
        predictor.predict(jpeg)  # measures the inference plan once
    for _ in range(args.runs):
        for flips, predictor in predictors.items():
            times[flips].extend(timed(partial(predictor.predict, jpeg), 1))
    one, three = statistics.median(times[False]), statistics.median(times[True])
    print(
        f"    one pass {one:.3f} s per photo, with flips {three:.3f} s ({three / one:.2f}x); "
        f"target < 1 s on 2 cores"
    )
    return one, three


def whole_pixels(source: Path | bytes, size: int | None) -> torch.Tensor:
    """uint8 (1, 3, H, W) of a whole image as the whole-image path sees it at ``size``."""
    target = None if size is None else (COLS * size, ROWS * size)
    loaded = load_image(source, reduce_to=target)
    return pixels_to_tensor(whole_image_pixels(loaded.image, target), torch.device("cpu"))


def section_int8(
    args: argparse.Namespace,
    trained: ModelBundle,
    size: int | None,
    jpeg: bytes,
    train_root: Path,
    test_root: Path,
) -> Int8Gate | None:
    """int8 of the trained SeaFeats against fp32: its gate on the test images, its speed."""
    fp32 = InferenceNetwork(
        trained, path="whole", rows=ROWS, cols=COLS, variant=Variant(None, channels_last=False)
    )
    calibration = [whole_pixels(p, size) for p in sorted(train_root.rglob("*.png"))[:8]]
    start = time.perf_counter()
    try:
        int8 = quantize_network(fp32, calibration)
    except Int8Unsupported as exc:
        print(f"    int8: not offered ({exc})")
        return None
    quantize_s = time.perf_counter() - start
    fp32_probs, int8_probs = [], []
    with torch.inference_mode():
        for path in sorted(test_root.rglob("*.png")):
            pixels = whole_pixels(path, size)
            fp32_probs.append(ensemble_logits([fp32(pixels)]).numpy())
            int8_probs.append(ensemble_logits([int8(pixels)]).numpy())
        photo = whole_pixels(jpeg, size)
        speeds = {}
        for name, network in (("fp32", fp32), ("int8", int8)):
            network(photo)
            speeds[name] = statistics.median(timed(partial(network, photo), args.runs + 2))
    gate = int8_gate(np.concatenate(fp32_probs), np.concatenate(int8_probs))
    print(
        f"    int8 (torch.ao x86 FX quantization of seafeats, calibrated on 8 train images "
        f"in {quantize_s:.1f} s): model {speeds['int8']:.4f} s vs fp32 {speeds['fp32']:.4f} s "
        f"on the photo; same argmax on {100 * gate.agree:.1f}% of {gate.patches} test "
        f"patches, max |prob diff| {gate.max_prob_diff:.4f}"
    )
    faster = speeds["int8"] < speeds["fp32"]
    if gate.passed and faster:
        print("    int8: qualifies (faster, >= 99% same argmax, probabilities within 0.02)")
    else:
        why = ([] if faster else ["not faster than fp32"]) + ([] if gate.passed else [gate.reason])
        print(f"    int8: not offered ({'; '.join(why)})")
    return gate


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer runs, images and epochs")
    parser.add_argument("--precision", choices=("auto", "fp32"), default="auto")
    parser.add_argument("--runs", type=int, default=None, help="timed runs per setting")
    parser.add_argument("--ref-runs", type=int, default=None, help="runs of (a) (slow)")
    parser.add_argument("--train-images", type=int, default=64)
    parser.add_argument("--test-images", type=int, default=40)
    parser.add_argument("--epochs", type=int, default=10, help="most SeaFeats epochs")
    parser.add_argument("--train-budget-s", type=float, default=150.0)
    parser.add_argument("--budget-s", type=float, default=540.0, help="whole run's budget")
    parser.add_argument(
        "--sections",
        type=lambda text: set(text.split(",")),
        default=set(SECTIONS),
        help=f"comma-separated subset of {','.join(SECTIONS)} (default: all)",
    )
    parser.add_argument("--photo", type=Path, default=DEFAULT_PHOTO)
    parser.add_argument("--device", default=None)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workdir", type=Path, default=None, help="keep data and models here")
    parser.add_argument(
        "--plans",
        type=Path,
        default=None,
        help="plan cache file (default: a fresh one, so every variant is measured)",
    )
    args = parser.parse_args()
    if args.quick:
        args.train_images, args.test_images, args.epochs = 16, 8, 2
        args.train_budget_s = min(args.train_budget_s, 40.0)
    args.runs = args.runs or (2 if args.quick else 3)
    args.ref_runs = args.ref_runs or (1 if args.quick else 2)
    budget = Budget(args.budget_s)
    device = pick_device(args.device)
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench-inference-"))
    args.plans = PlanCache(args.plans or work / "plans.json")

    print("== environment")
    print(f"{device_name(device)}; device {device}; torch {torch.__version__}")
    print(
        f"threads {torch.get_num_threads()} of {os.cpu_count()} CPUs; bf16 units: "
        f"{autocast_dtype(device) is not None}; load average {os.getloadavg()}"
    )
    print(f"requested precision {args.precision!r}; plan file {args.plans.path}")
    jpeg = make_image(args.photo)
    print(f"photo {WIDTH}x{HEIGHT} from {args.photo.name}, {len(jpeg) / 1e6:.1f} MB JPEG")

    print("\n== machine matmul rate (n grows while one call stays short)")
    rates = measure_rates(device)
    native = (
        section_reference_and_native(args, device, jpeg, rates, budget)
        if "native" in args.sections
        else None
    )
    # Training alone takes --train-budget-s; sizes, ensemble and int8 about as long again.
    # It runs before the second backbone: the default-size figures are what a user feels.
    resolution = None
    if "resolution" in args.sections and budget.allows(
        2 * args.train_budget_s, "the resolution question and the default size"
    ):
        trained, default, roots = section_resolution(args, device, jpeg, work, budget)
        resolution = (
            default,
            *section_default(args, device, jpeg, trained, default, roots, budget),
        )
    other = (
        section_native_backbone(args, device, jpeg, rates, budget, native, "efficientnet_lite0")
        if "backbone" in args.sections
        else None
    )

    flips = section_flips(args, device, jpeg) if "flips" in args.sections else None

    print("\n== summary")
    print(f"cpu                    {device_name(device)}, {torch.get_num_threads()} threads")
    if native is not None:
        print(f"(a) reference          {native.reference_s:7.3f} s/photo (fp32)")
        print(
            f"(b) Predictor, native  {native.predictor_s:7.3f} s/photo   (a)/(b) = "
            f"{native.reference_s / native.predictor_s:.1f}x; {100 * native.share:.0f}% of the "
            f"{native.used} matmul rate (target >= 60% of fp32)"
        )
    if other is not None:
        print(
            f"(b) {other.backbone:<18} {other.seconds:7.3f} s/photo (seafeats alone); "
            f"{100 * other.share:.0f}% of the {other.used} matmul rate"
        )
    if resolution is None:
        print("default resolution     not measured (out of budget)")
    else:
        default, default_s, gate = resolution
        print(
            f"default resolution     {default.label}: {default_s:.3f} s/photo for the two-model "
            f"ensemble (target < 1 s on 2 cores), seafeats F1 {default.f1:.1f}"
        )
        if gate is not None:
            print(f"int8                   {'gate passed' if gate.passed else gate.reason}")
    if flips is not None:
        print(
            f"test-time flips        {flips[1]:.3f} s/photo for the default ensemble "
            f"({flips[1] / flips[0]:.2f}x one pass, {flips[0]:.3f} s; target < 1 s on 2 cores)"
        )
    print(f"bench wall time        {budget.elapsed():.0f} s; load average {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
