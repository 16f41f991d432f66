"""How short a fine-tune after a review can be: test F1 and wall time of retrains that
start from the trained model, as the service's automatic retraining does.

On the photographic bench (``bench.recipes.build_bench``: 64 training and 40 test
images with true cells), SeaFeats is trained once per seed with the library's defaults
(the first Train; the bundle is kept in the workdir, so reruns skip it). A review is
then simulated: the true cells of ``--reviewed`` training images, those the model gets
most wrong (ties: least sure; ``--pick uncertain``: least sure only, the review
queue's order without its label-contradiction bonus), become the reviewed cells CSV.
Each variant fine-tunes the trained model with them (``init`` the bundle and reviewed
cells weighted ``ml.options.REVIEWED_WEIGHT``, as a train job with ``init: "active"``
does) and differs only in what its entry says: epochs, a frozen encoder (head only),
or the reviewed images plus a sample of the others instead of every image.

Every run appends one JSON line to ``--results`` as soon as it ends (runs already there
are skipped), so a sweep can be cut short, resumed and summarised later::

    .venv/bin/python -m bench.finetune --threads 1 --seeds 0,1,2
    .venv/bin/python -m bench.finetune --variants ep2,ep3-frozen --seeds 0
    .venv/bin/python -m bench.finetune --summary /tmp/seagrass-finetune/results.jsonl

Per variant the summary gives test F1 before and after (mean over seeds), the gain's
share of the 10-epoch fine-tune's gain, wall time and seconds per epoch, and wall time
as a ratio of the 10-epoch fine-tune's in the same process (timings move with the load;
the ratio much less). CPU model, threads and load average go into every record.
"""

from __future__ import annotations

import argparse
import json
import random
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from bench.recipes import CPU, BenchData, build_bench, machine, read_results, score
from ml.bundle import load_bundle
from ml.device import cpu_model
from ml.imageio import find_images
from ml.labels import CellLabel, image_key, read_cell_label_rows, write_cell_labels
from ml.models import PatchClassifier
from ml.options import REVIEWED_WEIGHT
from ml.patches import load_whole_image, normalize
from ml.training.checkpoint import checkpoint_path_for
from ml.training.progress import Progress
from ml.training.seafeats import predict_cells, train_seafeats

BENCH = "photographic"


@dataclass(frozen=True)
class Variant:
    """A fine-tune: SeaFeats settings over the library's defaults; ``others`` trains on
    the reviewed images plus that many of the rest (None: every image)."""

    about: str
    seafeats: dict[str, Any] = field(default_factory=dict)
    others: int | None = None


VARIANTS: dict[str, Variant] = {
    "ep1": Variant("1 epoch, every image", {"epochs": 1}),
    "ep2": Variant("2 epochs, every image", {"epochs": 2}),
    "ep3": Variant("3 epochs, every image", {"epochs": 3}),
    "ep5": Variant("5 epochs, every image", {"epochs": 5}),
    "ep10": Variant("10 epochs, every image (the train jobs' default)", {"epochs": 10}),
    "ep2-frozen": Variant("2 epochs, head only", {"epochs": 2, "freeze_encoder": True}),
    "ep3-frozen": Variant("3 epochs, head only", {"epochs": 3, "freeze_encoder": True}),
    "ep5-frozen": Variant("5 epochs, head only", {"epochs": 5, "freeze_encoder": True}),
    "ep3-sample16": Variant("3 epochs, reviewed images + 16 others", {"epochs": 3}, others=16),
    "ep5-sample16": Variant("5 epochs, reviewed images + 16 others", {"epochs": 5}, others=16),
}
DEFAULT_VARIANTS = "ep2-frozen,ep3-frozen,ep1,ep3,ep10,ep2,ep3-sample16"
REFERENCE = "ep10"


class FinetuneBench:
    """One seed's trained model, its simulated review and the fine-tunes from it."""

    def __init__(self, data: BenchData, args: argparse.Namespace, seed: int) -> None:
        self.data, self.args, self.seed = data, args, seed
        self.work: Path = args.workdir
        self.rows, self.cols = data.train.rows, data.train.cols
        self.grid: dict[str, Any] = {
            "rows": self.rows,
            "cols": self.cols,
            "patch_size": data.patch_size,
        }
        self.base_path = self.work / f"base-{seed}.pt"

    def base_record(self) -> dict[str, Any]:
        """Train (or reuse) the seed's model; its record (wall time only when trained)."""
        seconds = None  # reused, or resumed after a cut: no whole run to time
        if not self.base_path.is_file():
            resumed = checkpoint_path_for(self.base_path).is_file()
            started = time.perf_counter()
            train_seafeats(
                self.data.train.root,
                out=self.base_path,
                seed=self.seed,
                num_threads=self.args.threads,
                # A run cut short continues from its last epoch's checkpoint.
                resume=resumed,
                **self.grid,
            )
            seconds = None if resumed else round(time.perf_counter() - started, 1)
        model = load_bundle(self.base_path).model
        report = score(self.data, self.predict(model))
        return {
            "bench": BENCH,
            "variant": "base",
            "seed": self.seed,
            "f1": report.f1,
            "binary_f1": report.presence_f1,
            "total_s": seconds,
            **machine(),
        }

    def predict(self, model: PatchClassifier) -> torch.Tensor:
        return predict_cells(model, self.data.test_images, self.rows, self.cols, CPU)

    def review(self) -> tuple[Path, list[str]]:
        """The reviewed cells CSV (every true cell of the picked images) and their keys."""
        root = self.data.train.root
        paths = find_images(root)
        images = torch.stack(
            [load_whole_image(p, self.rows, self.cols, self.data.patch_size) for p in paths]
        )
        model = load_bundle(self.base_path).model.eval()
        with torch.no_grad():
            probs = model.forward_grid(normalize(images), self.rows, self.cols).float()
        probs = probs.softmax(-1).flatten(1, 2)  # (N, cells, classes)
        entropy = -(probs * probs.clamp_min(1e-12).log()).sum(-1) / torch.log(
            torch.tensor(float(probs.shape[-1]))
        )
        # The review queue's image score: the mean of its five least sure cells.
        unsure = entropy.topk(min(5, entropy.shape[1]), dim=1).values.mean(1)
        keys = [image_key(p, root) for p in paths]
        truth = {
            (c.image, c.row, c.col): c.label
            for c in read_cell_label_rows(self.data.train.cells_csv)
        }
        classes = list(self.data.train.classes)
        predicted = probs.argmax(-1)
        wrong = [
            sum(
                classes[int(predicted[i, r * self.cols + c])] != truth[(key, r, c)]
                for r in range(self.rows)
                for c in range(self.cols)
            )
            for i, key in enumerate(keys)
        ]

        def rank(i: int) -> tuple[float, float]:
            most_wrong = -wrong[i] if self.args.pick == "wrong" else 0
            return (most_wrong, -float(unsure[i]))

        picked = sorted(range(len(keys)), key=rank)[: self.args.reviewed]
        chosen = [keys[i] for i in picked]
        cells = [
            CellLabel(key, r, c, truth[(key, r, c)])
            for key in chosen
            for r in range(self.rows)
            for c in range(self.cols)
        ]
        csv = write_cell_labels(self.work / f"review-{self.seed}-{self.args.pick}.csv", cells)
        self.wrong_reviewed = sum(wrong[i] for i in picked)
        return csv, chosen

    def sample_root(self, chosen: list[str], others: int) -> Path:
        """A training folder of the reviewed images plus ``others`` more (links)."""
        root = self.data.train.root
        rest = [image_key(p, root) for p in find_images(root)]
        rest = [k for k in rest if k not in set(chosen)]
        keep = chosen + random.Random(self.seed).sample(rest, min(others, len(rest)))
        folder = self.work / f"sample-{self.seed}-{self.args.pick}-{others}" / "images"
        for key in keep:
            link = folder / key
            link.parent.mkdir(parents=True, exist_ok=True)
            if not link.exists():
                link.symlink_to((root / key).resolve())
        return folder

    def finetune(self, name: str, csv: Path, chosen: list[str]) -> dict[str, Any]:
        variant = VARIANTS[name]
        root = (
            self.data.train.root
            if variant.others is None
            else self.sample_root(chosen, variant.others)
        )
        marks: list[tuple[float, str, int]] = []

        def progress(report: Progress) -> None:
            if report.stage == "templates" or (report.stage == "seafeats" and report.step == 1):
                marks.append((time.perf_counter(), report.stage, report.epoch))

        started = time.perf_counter()
        bundle = train_seafeats(
            root,
            out=self.work / f"ft-{name}-{self.seed}-{self.args.pick}.pt",
            init=self.base_path,
            cell_labels=csv,
            reviewed_weight=REVIEWED_WEIGHT,
            seed=self.seed,
            num_threads=self.args.threads,
            progress=progress,
            **self.grid,
            **variant.seafeats,
        )
        seconds = time.perf_counter() - started
        epochs = bundle.meta.provenance.get("history") or []
        epoch_s = [float(h["wall_s"]) for h in epochs if "wall_s" in h]
        # Template pass of each epoch: from its "templates" report to its first step.
        starts: dict[int, float] = {}
        firsts: dict[int, float] = {}
        for at, stage, epoch in marks:  # the first of each (the epoch's end reports too)
            (starts if stage == "templates" else firsts).setdefault(epoch, at)
        templates_s = [firsts[e] - starts[e] for e in starts if e in firsts]
        report = score(self.data, self.predict(bundle.model))
        return {
            "bench": BENCH,
            "variant": name,
            "seed": self.seed,
            "pick": self.args.pick,
            "reviewed_images": len(chosen),
            "reviewed_wrong_cells": self.wrong_reviewed,
            "train_images": len(find_images(root)),
            "f1": report.f1,
            "binary_f1": report.presence_f1,
            "total_s": round(seconds, 1),
            "epoch_s": round(statistics.mean(epoch_s), 1) if epoch_s else None,
            "templates_s": round(statistics.mean(templates_s), 1) if templates_s else None,
            "outside_epochs_s": round(seconds - sum(epoch_s), 1),
            **machine(),
        }


def summary(records: list[dict[str, Any]]) -> str:
    """Per variant: F1 before/after (mean over seeds), share of the reference gain, times."""
    latest = {(r["variant"], r["seed"], r.get("pick")): r for r in records}
    base = {r["seed"]: r for r in latest.values() if r["variant"] == "base"}
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for record in latest.values():
        if record["variant"] != "base" and record["seed"] in base:
            groups.setdefault((record["variant"], record["pick"]), []).append(record)

    def gain(runs: list[dict[str, Any]]) -> float:
        return statistics.mean(100 * (r["f1"] - base[r["seed"]]["f1"]) for r in runs)

    lines = [
        f"{'variant':<14} {'pick':<9} {'n':>2} {'imgs':>4}  {'F1 before':>9} {'after':>6} "
        f"{'gain':>6} {'of ep10':>7}  {'wall s':>6} {'s/epoch':>7} {'tmpl s':>6} "
        f"{'x ep10':>6}  cpu / threads / load"
    ]
    for (name, pick), runs in sorted(
        groups.items(), key=lambda item: (item[0][1], list(VARIANTS).index(item[0][0]))
    ):
        seeds = {r["seed"] for r in runs}
        reference = [r for r in groups.get((REFERENCE, pick), []) if r["seed"] in seeds]
        share = ""
        if len(reference) == len(runs) and gain(reference) > 0:
            share = f"{100 * gain(runs) / gain(reference):6.0f}%"
        ref_wall = {r["seed"]: r["total_s"] for r in reference}
        ratio = (
            f"{statistics.mean(r['total_s'] / ref_wall[r['seed']] for r in runs):6.2f}"
            if len(ref_wall) == len(runs)
            else ""
        )
        before = statistics.mean(100 * base[r["seed"]]["f1"] for r in runs)
        after = statistics.mean(100 * r["f1"] for r in runs)
        loads = sorted(r["load_1min"] for r in runs)
        epoch_s = [r["epoch_s"] for r in runs if r.get("epoch_s") is not None]
        templates = [r["templates_s"] for r in runs if r.get("templates_s") is not None]
        lines.append(
            f"{name:<14} {pick:<9} {len(runs):>2} {runs[0]['train_images']:>4}  "
            f"{before:9.1f} {after:6.1f} {gain(runs):+6.1f} {share:>7}  "
            f"{statistics.mean(r['total_s'] for r in runs):6.0f} "
            f"{statistics.mean(epoch_s) if epoch_s else 0:7.1f} "
            f"{statistics.mean(templates) if templates else 0:6.1f} {ratio:>6}  "
            f"{runs[0]['cpu']} / {runs[0]['threads']} / load {loads[0]}-{loads[-1]}"
        )
    first = [r["total_s"] for r in base.values() if r.get("total_s")]
    if first:
        lines.append(
            f"first Train (10 epochs from ImageNet): {statistics.mean(first):.0f} s mean over "
            f"{len(first)} seed(s); base test F1 "
            f"{statistics.mean(100 * r['f1'] for r in base.values()):.1f}"
        )
    return "\n".join(lines)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default=DEFAULT_VARIANTS, help="comma-separated")
    parser.add_argument("--seeds", default="0,1,2", help="comma-separated training seeds")
    parser.add_argument("--reviewed", type=int, default=8, help="images whose cells are reviewed")
    parser.add_argument("--pick", choices=("wrong", "uncertain"), default="wrong")
    parser.add_argument("--train-images", type=int, default=64)
    parser.add_argument("--test-images", type=int, default=40)
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/seagrass-finetune"))
    parser.add_argument("--results", type=Path, default=None, help="JSON lines file to append")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--summary", type=Path, nargs="+", default=None, help="only summarise")
    parser.add_argument("--list", action="store_true", help="list the variants and exit")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.list:
        for name, variant in VARIANTS.items():
            print(f"{name:<14} {variant.about}")
        return 0
    if args.summary is not None:
        print(summary([r for path in args.summary for r in read_results(path)]))
        return 0
    names = [n.strip() for n in args.variants.split(",") if n.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; see --list")
    if args.threads:
        torch.set_num_threads(args.threads)
    results = args.results or args.workdir / "results.jsonl"
    args.workdir.mkdir(parents=True, exist_ok=True)
    data = build_bench(
        BENCH, args.workdir, train_images=args.train_images, test_images=args.test_images
    )
    print(f"{BENCH} bench: {len(data.test_images)} test images; {cpu_model()}", flush=True)

    def append(record: dict[str, Any]) -> None:
        with results.open("a", encoding="utf-8") as handle:
            handle.write(json.dumps(record) + "\n")

    # Seed by seed, so a sweep cut short has whole seeds.
    for seed in [int(s) for s in args.seeds.split(",")]:
        bench = FinetuneBench(data, args, seed)
        if not any(r["variant"] == "base" and r["seed"] == seed for r in read_results(results)):
            record = bench.base_record()
            append(record)
            print(
                f"base seed {seed}: F1 {100 * record['f1']:.1f}, {record['total_s']} s", flush=True
            )
        done = {(r["variant"], r["seed"], r.get("pick")) for r in read_results(results)}
        review = bench.review()
        for name in names:
            if (name, seed, args.pick) in done:
                continue
            record = bench.finetune(name, *review)
            append(record)
            print(
                f"{name} seed {seed}: F1 {100 * record['f1']:.1f}, {record['total_s']:.0f} s "
                f"({record['epoch_s']} s/epoch, load {record['load_1min']})",
                flush=True,
            )
    print(summary(read_results(results)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
