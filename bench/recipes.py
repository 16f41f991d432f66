"""Which SeaFeats recipe makes the best map: a thin driver over the trainers.

On benches with true cell labels, the photographic one (``bench.photographic``:
crops of real photos), the procedural one (``ml.synthetic``) and a sparse procedural
one (one seagrass class covering a fifth to a half of its images), trains each recipe
with several seeds and scores every test cell: class-weighted F1 (support-weighted over
the four classes) and binary F1 (seagrass vs background). Beside them it prints the
naive baseline (every cell gets its image's label) and, as recipes named
``supervised*``, the same network trained on the true cells of the training images.

Every run appends one JSON line to ``--results`` as soon as it ends, so a sweep can be
cut short, resumed (runs already in the file are skipped) and summarised later::

    .venv/bin/python -m bench.recipes --bench photographic --recipes random,supervised \\
        --seeds 0,1,2 --results /tmp/recipes.jsonl
    .venv/bin/python -m bench.recipes --summary /tmp/recipes.jsonl
    .venv/bin/python -m bench.recipes --list

Recipes differ from the service's Train SeaFeats settings (``BASE``) only where their
entry says so. CPU threads, the CPU model and the load average go into every record:
F1 does not depend on load, wall time does.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ml.bundle import load_bundle
from ml.device import cpu_has_fast_bf16, cpu_model
from ml.evaluate import score_naive
from ml.imageio import find_images
from ml.metrics import Report, classification_report
from ml.models import PatchClassifier
from ml.patches import load_whole_image, normalize
from ml.synthetic import SyntheticSurvey, make_survey
from ml.training.checkpoint import checkpoint_path_for
from ml.training.seafeats import load_cell_grid, predict_cells, train_seafeats
from ml.training.simclr import train_simclr

CPU = torch.device("cpu")
BENCHES = ("photographic", "procedural", "sparse", "hard")
FOUR_CLASSES = ("Background", "Ferny", "Rounded", "Strappy")

# What the service's Train SeaFeats job ran when this bench began (10 epochs at 64 px,
# random init, the trainer's lr, batch, pseudo-label rule and class weights), spelled
# out so a run stays comparable when the defaults move; recipes say what they change.
BASE: dict[str, Any] = {
    "epochs": 10,
    "init": "random",
    "backbone": "resnet18",
    "lr": 1e-4,
    "batch_size": 3,
    # The paper's image-level templates, as every recipe had before refinement existed.
    "refine_rounds": 0,
}


# The default backbone and init (EfficientNet-Lite0 from its packaged ImageNet weights).
EFFNET: dict[str, Any] = {"backbone": "efficientnet_lite0", "init": "imagenet"}


@dataclass(frozen=True)
class Recipe:
    """SeaFeats settings over ``BASE``; ``simclr`` pretrains the encoder first."""

    about: str
    seafeats: dict[str, Any] = field(default_factory=dict)
    simclr: dict[str, Any] | None = None
    supervised: bool = False


RECIPES: dict[str, Recipe] = {
    "random": Recipe("the service's settings: random init, 10 epochs"),
    "random-5ep": Recipe("random init, 5 epochs", {"epochs": 5}),
    "random-20ep": Recipe("random init, 20 epochs", {"epochs": 20}),
    "random-whole": Recipe(
        "random init, templates from whole-image features (the paper's pooling)",
        {"label_features": "whole"},
    ),
    "random-online": Recipe(
        "random init, pseudo-labels updated every batch", {"online_labels": True}
    ),
    "random-uniform-weights": Recipe(
        "random init, all class weights 1", {"class_weights": [1.0, 1.0, 1.0, 1.0]}
    ),
    "random-enc-lr-1e-5": Recipe("random init, encoder lr 1e-5", {"encoder_lr": 1e-5}),
    "random-lr-1e-3": Recipe("random init, head lr 1e-3 (encoder 1e-4)", {"lr": 1e-3}),
    "effnet-imagenet": Recipe("EfficientNet-Lite0, ImageNet init", EFFNET),
    "effnet-imagenet-5ep": Recipe(
        "EfficientNet-Lite0, ImageNet init, 5 epochs", {**EFFNET, "epochs": 5}
    ),
    # The template rule measured on the default backbone and init.
    "effnet-imagenet-whole": Recipe(
        "EfficientNet-Lite0 ImageNet, templates from whole-image features",
        {**EFFNET, "label_features": "whole"},
    ),
    "effnet-imagenet-online": Recipe(
        "EfficientNet-Lite0 ImageNet, pseudo-labels updated every batch",
        {**EFFNET, "online_labels": True},
    ),
    "effnet-imagenet-uniform-weights": Recipe(
        "EfficientNet-Lite0 ImageNet, all class weights 1",
        {**EFFNET, "class_weights": [1.0, 1.0, 1.0, 1.0]},
    ),
    "effnet-imagenet-enc-lr-1e-5": Recipe(
        "EfficientNet-Lite0 ImageNet, encoder lr 1e-5", {**EFFNET, "encoder_lr": 1e-5}
    ),
    "effnet-imagenet-refined": Recipe(
        "EfficientNet-Lite0 ImageNet, templates rebuilt from the cells each label claims",
        {**EFFNET, "refine_rounds": 20},
    ),
    "effnet-imagenet-refined-uniform-weights": Recipe(
        "the default (refined templates), all class weights 1",
        {**EFFNET, "refine_rounds": 20, "class_weights": [1.0, 1.0, 1.0, 1.0]},
    ),
    "effnet-imagenet-refined-enc-lr-1e-5": Recipe(
        "the default (refined templates), encoder lr 1e-5 (the paper's)",
        {**EFFNET, "refine_rounds": 20, "encoder_lr": 1e-5},
    ),
    "effnet-imagenet-refined-5ep": Recipe(
        "the default (refined templates), 5 epochs", {**EFFNET, "refine_rounds": 20, "epochs": 5}
    ),
    "effnet-imagenet-refined-20ep": Recipe(
        "the default (refined templates), 20 epochs",
        {**EFFNET, "refine_rounds": 20, "epochs": 20},
    ),
    "effnet-imagenet-refined-1": Recipe(
        "EfficientNet-Lite0 ImageNet, one template rebuild per epoch",
        {**EFFNET, "refine_rounds": 1},
    ),
    "effnet-imagenet-refined-strong": Recipe(
        "the default (refined templates), strong colour/contrast/blur/scale augmentation",
        {**EFFNET, "refine_rounds": 20, "augment": "strong"},
    ),
    "effnet-imagenet-refined-cast": Recipe(
        "the default (refined templates), flips with water colour casts",
        {**EFFNET, "refine_rounds": 20, "augment": "cast"},
    ),
    "effnet-imagenet-refined-present": Recipe(
        "the default (refined templates), an image's tag read as 'this class is present'",
        {**EFFNET, "refine_rounds": 20, "tag_rule": "present"},
    ),
    "effnet-random": Recipe("EfficientNet-Lite0, random init", {"backbone": "efficientnet_lite0"}),
    "simclr": Recipe("SimCLR pretext 10 epochs, then SeaFeats from it", simclr={"epochs": 10}),
    "simclr-crop32": Recipe(
        "SimCLR 10 epochs with 32 px crops of 64 px patches, then SeaFeats",
        simclr={"epochs": 10, "crop_size": 32},
    ),
    "simclr-crop48": Recipe(
        "SimCLR 10 epochs with 48 px crops of 64 px patches, then SeaFeats",
        simclr={"epochs": 10, "crop_size": 48},
    ),
    "simclr-jitter-0.8": Recipe(
        "SimCLR 10 epochs with colour jitter 0.8 (SimCLR paper's strength), then SeaFeats",
        simclr={"epochs": 10, "colour_jitter": 0.8},
    ),
    "simclr-jitter-0": Recipe(
        "SimCLR 10 epochs without colour jitter, then SeaFeats",
        simclr={"epochs": 10, "colour_jitter": 0.0},
    ),
    "supervised": Recipe(
        "upper bound: random init trained on the true cells",
        supervised=True,
    ),
    "supervised-lr-1e-3": Recipe(
        "upper bound: random init trained on the true cells, lr 1e-3 for head and encoder",
        {"lr": 1e-3, "encoder_lr": 1e-3},
        supervised=True,
    ),
    "supervised-effnet": Recipe(
        "upper bound: EfficientNet-Lite0 ImageNet init trained on the true cells",
        EFFNET,
        supervised=True,
    ),
    "supervised-effnet-20ep": Recipe(
        "upper bound: EfficientNet-Lite0 ImageNet init on the true cells, 20 epochs",
        {**EFFNET, "epochs": 20},
        supervised=True,
    ),
}


@dataclass
class BenchData:
    """A train and a test survey with true cells, and the test images as tensors."""

    name: str
    train: SyntheticSurvey
    test: SyntheticSurvey
    patch_size: int
    test_images: torch.Tensor
    truth: torch.Tensor
    cases: dict[str, torch.Tensor] = field(default_factory=dict)


def build_bench(name: str, work: Path, *, train_images: int, test_images: int) -> BenchData:
    """Write (or reuse) the named bench's surveys under ``work``."""
    class_names: tuple[str, ...] = FOUR_CLASSES
    if name == "photographic":
        from bench.photographic import make_photographic_survey

        rows, cols, patch = 5, 8, 64

        def make(folder: Path, images: int, seed: int) -> SyntheticSurvey:
            return make_photographic_survey(folder, images=images, seed=seed, rows=rows, cols=cols)

    elif name == "hard":
        from bench.hard_survey import make_hard_survey

        rows, cols, patch = 5, 8, 64

        def make(folder: Path, images: int, seed: int) -> SyntheticSurvey:
            return make_hard_survey(folder, images=images, seed=seed, rows=rows, cols=cols)

    elif name == "procedural":
        rows, cols, patch = 3, 4, 32

        def make(folder: Path, images: int, seed: int) -> SyntheticSurvey:
            return make_survey(
                folder, images=images, seed=seed, rows=rows, cols=cols, cell_size=(patch, patch)
            )

    elif name == "sparse":
        # Sparse meadows (a fifth to a half of a seagrass image's cells), one seagrass
        # class: most cells of a seagrass image are seabed, the hard case for templates.
        rows, cols, patch, class_names = 3, 4, 32, ("Background", "Strappy")

        def make(folder: Path, images: int, seed: int) -> SyntheticSurvey:
            return make_survey(
                folder,
                images=images,
                seed=seed,
                rows=rows,
                cols=cols,
                cell_size=(patch, patch),
                classes=class_names,
                seagrass_share=(0.2, 0.5),
            )

    else:
        raise SystemExit(f"unknown bench {name!r}: one of {', '.join(BENCHES)}")
    folders = {
        split: work / f"{name}-{split}-{count}"
        for split, count in (("train", train_images), ("test", test_images))
    }
    surveys = {}
    for (split, folder), seed in zip(folders.items(), (1, 2), strict=True):
        if not (folder / "cells.csv").is_file():
            count = train_images if split == "train" else test_images
            surveys[split] = make(folder, count, seed)
        else:
            surveys[split] = _existing_survey(folder, rows, cols, class_names)
    test = surveys["test"]
    paths = find_images(test.root)
    classes = list(test.classes)
    truth, _ = load_cell_grid(test.cells_csv, paths, test.root, classes, rows, cols)
    images = torch.stack([load_whole_image(p, rows, cols, patch) for p in paths])
    cases = case_masks(test, paths, truth)
    return BenchData(name, surveys["train"], test, patch, images, truth, cases)


def case_masks(
    survey: SyntheticSurvey, paths: list[Path], truth: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Which test cells belong to each hard case, (N, rows, cols) masks; none for a
    bench that does not record its cases (only ``bench.hard_survey`` does)."""
    folder = survey.root.parent
    if not (folder / "cell_cases.csv").is_file():
        return {}
    index = {p.relative_to(survey.root).as_posix(): i for i, p in enumerate(paths)}
    purity = torch.ones(truth.shape)
    minority = torch.zeros(truth.shape, dtype=torch.bool)
    with (folder / "cell_cases.csv").open(encoding="utf-8") as handle:
        for row in csv.DictReader(handle):
            at = (index[row["image"]], int(row["row"]), int(row["col"]))
            purity[at] = float(row["purity"])
            minority[at] = row["minority"] == "1"
    red_cast = torch.ones(len(paths))
    open_water = torch.zeros(len(paths), dtype=torch.bool)
    with (folder / "image_cases.csv").open(encoding="utf-8") as handle:
        for row in csv.DictReader(handle):
            red_cast[index[row["image"]]] = float(row["red_cast"])
            open_water[index[row["image"]]] = row["open_water"] == "True"
    rows = truth.shape[1]
    row_of = torch.arange(rows).view(1, rows, 1).expand(truth.shape)
    per_image = (-1, 1, 1)
    return {
        "pure cells (purity >= 0.9)": purity >= 0.9,
        "mixed cells (purity < 0.9)": purity < 0.9,
        "minority morphotype cells": minority,
        "seagrass cells": truth > 0,
        "near rows (bottom 2)": row_of >= rows - 2,
        "far rows (top 2)": row_of < 2,
        "strong cast (red x < 0.55)": (red_cast < 0.55).view(per_image).expand(truth.shape),
        "mild cast (red x >= 0.75)": (red_cast >= 0.75).view(per_image).expand(truth.shape),
        "photos with open water": open_water.view(per_image).expand(truth.shape),
    }


def case_scores(data: BenchData, predicted: torch.Tensor) -> dict[str, dict[str, float]]:
    """Accuracy and class-weighted F1 over the cells of each hard case."""
    out = {}
    classes = list(data.test.classes)
    for name, mask in data.cases.items():
        keep = mask & (data.truth >= 0)
        if not keep.any():
            continue
        truth, guess = data.truth[keep].numpy(), predicted[keep].numpy()
        report = classification_report(truth, guess, classes)
        out[name] = {
            "accuracy": float((truth == guess).mean()),
            "f1": report.f1,
            "cells": int(keep.sum()),
        }
    return out


def _existing_survey(
    folder: Path, rows: int, cols: int, classes: tuple[str, ...]
) -> SyntheticSurvey:
    root = folder / "images"
    keys = tuple(p.relative_to(root).as_posix() for p in find_images(root))
    return SyntheticSurvey(root, folder / "cells.csv", classes, rows, cols, keys)


def score(data: BenchData, predicted: torch.Tensor) -> Report:
    mask = data.truth >= 0
    classes = list(data.test.classes)
    return classification_report(data.truth[mask].numpy(), predicted[mask].numpy(), classes)


def run_recipe(
    data: BenchData, name: str, seed: int, work: Path, threads: int | None
) -> dict[str, Any]:
    """Train one recipe with one seed; its scores and timings as a JSON-safe record."""
    recipe = RECIPES[name]
    settings = {**BASE, **recipe.seafeats}
    grid: dict[str, Any] = {
        "rows": data.train.rows,
        "cols": data.train.cols,
        "patch_size": data.patch_size,
    }
    timings: dict[str, float] = {}
    started = time.perf_counter()
    if recipe.simclr is not None:
        encoder = work / f"{data.name}-{name}-{seed}-simclr.pt"
        train_simclr(
            data.train.root,
            out=encoder,
            seed=seed,
            num_threads=threads,
            backbone=settings.get("backbone", "resnet18"),
            **grid,
            **recipe.simclr,
        )
        settings["init"] = encoder
        timings["simclr_s"] = time.perf_counter() - started
    if recipe.supervised:
        settings["cell_labels"] = data.train.cells_csv
    trained = time.perf_counter()
    out = work / f"{data.name}-{name}-{seed}.pt"
    # A run cut short (a killed sweep) continues from its last epoch's checkpoint.
    resume = checkpoint_path_for(out).is_file()
    bundle = train_seafeats(
        data.train.root,
        out=out,
        seed=seed,
        resume=resume,
        num_threads=threads,
        **grid,
        **settings,
    )
    timings["seafeats_s"] = time.perf_counter() - trained
    scores = test_scores(data, bundle.model)
    timings["total_s"] = time.perf_counter() - started
    return {
        "bench": data.name,
        "recipe": name,
        "seed": seed,
        **scores,
        "collapsed": bool(bundle.meta.provenance.get("collapsed")),
        **{k: round(v, 1) for k, v in timings.items()},
        **machine(),
    }


def test_scores(data: BenchData, model: PatchClassifier) -> dict[str, Any]:
    """A trained model's scores on the test survey, plain and with test-time flips."""
    predicted = predict_cells(model, data.test_images, data.train.rows, data.train.cols, CPU)
    report = score(data, predicted)
    flipped = predict_with_flips(model, data)
    flipped_report = score(data, flipped)
    return {
        "f1": report.f1,
        "binary_f1": report.presence_f1,
        "per_class_f1": {s.name: s.f1 for s in report.per_class},
        "cases": case_scores(data, predicted),
        # Test-time flips cost no training: every run is also scored with them.
        "flips_f1": flipped_report.f1,
        "flips_binary_f1": flipped_report.presence_f1,
        "flips_cases": case_scores(data, flipped),
    }


def rescore(path: Path, work: Path, train_images: int, test_images: int) -> list[dict[str, Any]]:
    """The records of ``path`` scored again from the bundles their runs left in ``work``
    (after the scoring changed); records without a bundle stay as they were."""
    out = []
    benches: dict[str, BenchData] = {}
    for record in read_results(path):
        bundle_path = work / f"{record['bench']}-{record['recipe']}-{record['seed']}.pt"
        if bundle_path.is_file():
            if record["bench"] not in benches:
                benches[record["bench"]] = build_bench(
                    record["bench"], work, train_images=train_images, test_images=test_images
                )
            model = load_bundle(bundle_path).model
            record = {**record, **test_scores(benches[record["bench"]], model)}
        out.append(record)
    return out


@torch.no_grad()
def predict_with_flips(
    model: PatchClassifier, data: BenchData, batch_size: int = 8
) -> torch.Tensor:
    """Cells predicted from the mean logits of the photo as it is, mirrored left to
    right and upside down (each mirrored grid turned back first), as ``ml.Predictor``
    does with ``flips``."""
    rows, cols = data.train.rows, data.train.cols
    model.eval()
    chunks = []
    for start in range(0, data.test_images.shape[0], batch_size):
        batch = normalize(data.test_images[start : start + batch_size])
        plain = model.forward_grid(batch, rows, cols).float()
        across = model.forward_grid(batch.flip(-1), rows, cols).float().flip(2)
        upside = model.forward_grid(batch.flip(-2), rows, cols).float().flip(1)
        chunks.append((plain + across + upside).argmax(-1))
    return torch.cat(chunks)


def machine() -> dict[str, Any]:
    return {
        "cpu": cpu_model(),
        "bf16_units": cpu_has_fast_bf16(),
        "threads": torch.get_num_threads(),
        "load_1min": round(os.getloadavg()[0], 1),
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def naive_record(data: BenchData) -> dict[str, Any]:
    report = score_naive(data.test.root, data.test.cells_csv, list(data.test.classes)).report()
    classes = list(data.test.classes)
    tags = [classes.index(p.parent.name) for p in find_images(data.test.root)]
    predicted = torch.tensor(tags).view(-1, 1, 1).expand(data.truth.shape)
    return {
        "bench": data.name,
        "recipe": "naive",
        "seed": 0,
        "f1": report.f1,
        "binary_f1": report.presence_f1,
        "cases": case_scores(data, predicted),
        "total_s": 0.0,
        **machine(),
    }


def read_results(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def summary(records: list[dict[str, Any]]) -> str:
    """Mean, standard deviation and range over seeds per (bench, recipe)."""
    latest = {(r["bench"], r["recipe"], r["seed"]): r for r in records}  # reruns: the last
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for record in latest.values():
        groups.setdefault((record["bench"], record["recipe"]), []).append(record)
    lines = [
        f"{'bench':<13} {'recipe':<24} {'n':>2}  {'F1 mean +- sd (min-max)':<26} "
        f"{'binary F1 mean +- sd':<21} {'wall s':>7}  cpu / load"
    ]
    for (bench, recipe), runs in sorted(groups.items()):
        f1 = [100 * r["f1"] for r in runs]
        binary = [100 * r["binary_f1"] for r in runs]
        wall = statistics.median(r.get("total_s", 0.0) for r in runs)
        sd = statistics.stdev(f1) if len(f1) > 1 else 0.0
        bsd = statistics.stdev(binary) if len(binary) > 1 else 0.0
        spread = f"{statistics.mean(f1):5.1f} +- {sd:4.1f} ({min(f1):.1f}-{max(f1):.1f})"
        loads = sorted({r["load_1min"] for r in runs})
        lines.append(
            f"{bench:<13} {recipe:<24} {len(runs):>2}  {spread:<26} "
            f"{statistics.mean(binary):5.1f} +- {bsd:4.1f}{'':<8} {wall:7.0f}  "
            f"{runs[0]['cpu']} / load {loads[0]}-{loads[-1]}"
        )
    return "\n".join(lines)


def case_summary(records: list[dict[str, Any]]) -> str:
    """Mean accuracy over seeds on each hard case, per recipe (and with test-time flips)."""
    latest = {(r["bench"], r["recipe"], r["seed"]): r for r in records if r.get("cases")}
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for record in latest.values():
        groups.setdefault((record["bench"], record["recipe"]), []).append(record)
    lines = []
    for (bench, recipe), runs in sorted(groups.items()):
        variants = [("", "cases", "f1")]
        if all("flips_cases" in r for r in runs):
            variants.append((" + flips", "flips_cases", "flips_f1"))
        for suffix, key, f1_key in variants:
            f1 = statistics.mean(100 * r[f1_key] for r in runs)
            lines.append(f"{bench} / {recipe}{suffix} ({len(runs)} seeds): F1 {f1:.1f}")
            for case in runs[0][key]:
                accuracy = [100 * r[key][case]["accuracy"] for r in runs]
                cells = runs[0][key][case]["cells"]
                lines.append(
                    f"    {case:<30} accuracy {statistics.mean(accuracy):5.1f}  ({cells} cells)"
                )
    return "\n".join(lines)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", choices=BENCHES, default="photographic")
    parser.add_argument("--recipes", default="random,supervised", help="comma-separated")
    parser.add_argument("--seeds", default="0,1,2", help="comma-separated training seeds")
    parser.add_argument("--train-images", type=int, default=64)
    parser.add_argument("--test-images", type=int, default=40)
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/seagrass-recipes"))
    parser.add_argument("--results", type=Path, default=None, help="JSON lines file to append")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument(
        "--summary", type=Path, nargs="+", default=None, help="only summarise these files"
    )
    parser.add_argument("--list", action="store_true", help="list the recipes and exit")
    parser.add_argument(
        "--rescore",
        action="store_true",
        help="score the --results file's runs again from their bundles in --workdir",
    )
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.list:
        for name, recipe in RECIPES.items():
            print(f"{name:<32} {recipe.about}")
        return 0
    if args.summary is not None:
        records = [r for path in args.summary for r in read_results(path)]
        print(summary(records))
        print(case_summary(records))
        return 0
    if args.rescore:
        if args.results is None:
            raise SystemExit("--rescore needs --results")
        records = rescore(args.results, args.workdir, args.train_images, args.test_images)
        args.results.write_text("".join(json.dumps(r) + "\n" for r in records), encoding="utf-8")
        print(summary(records))
        print(case_summary(records))
        return 0
    names = [n.strip() for n in args.recipes.split(",") if n.strip()]
    unknown = [n for n in names if n not in RECIPES]
    if unknown:
        raise SystemExit(f"unknown recipes {unknown}; see --list")
    seeds = [int(s) for s in args.seeds.split(",")]
    if args.threads:
        torch.set_num_threads(args.threads)
    results = args.results or args.workdir / "results.jsonl"
    args.workdir.mkdir(parents=True, exist_ok=True)
    data = build_bench(
        args.bench, args.workdir, train_images=args.train_images, test_images=args.test_images
    )
    done = {(r["bench"], r["recipe"], r["seed"]) for r in read_results(results)}
    pending = [("naive", 0)] + [(name, seed) for seed in seeds for name in names]
    print(f"{args.bench} bench: {len(data.test_images)} test images; {cpu_model()}", flush=True)
    for name, seed in pending:
        if (args.bench, name, seed) in done:
            continue
        record = (
            naive_record(data)
            if name == "naive"
            else run_recipe(data, name, seed, args.workdir, args.threads)
        )
        with results.open("a", encoding="utf-8") as handle:
            handle.write(json.dumps(record) + "\n")
        print(
            f"{name} seed {seed}: F1 {100 * record['f1']:.1f}, "
            f"binary {100 * record['binary_f1']:.1f}, {record.get('total_s', 0):.0f} s "
            f"(load {record['load_1min']})",
            flush=True,
        )
    print(summary([r for r in read_results(results) if r["bench"] == args.bench]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
