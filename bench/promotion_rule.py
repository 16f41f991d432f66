"""What the promotion rule should do after a first review batch when no image set aside
for scoring has been reviewed yet: measured on a synthetic survey, where every cell's
true label is known.

Each run (one seed): SeaFeats is trained from image labels alone (the active model a
project starts with); a reviewer then corrects every cell of ``--reviewed`` training
images, none of them set aside for scoring; the candidate is the active model
fine-tuned with those cells (what Train does). Each rule decides whether the candidate
replaces the active model, and the map that results is scored on true test cells the
reviewer never saw:

* ``keep``: keep the candidate as a candidate (the map stays the active model's);
* ``fine-tune``: promote every fine-tune of the active model;
* ``corrections``: promote when the candidate beats the active model by the margin on
  the corrections it learnt from (cells the active model never saw; the candidate's
  side is in-sample, so this checks that the fine-tune took them in, not that it
  generalises) - the service's rule (``app.flows.promotion.decide_unscored``);
* ``cross-val``: split the reviewed images in two; fine-tune on each half, score it and
  the active model on the other half's cells; promote when the mean gain is at least
  the policy's margin (costs two extra trainings).

Prints, per rule, how often it promoted, how often the promoted map was better or
worse on the test cells than the active one, and the median change of the map's F1.

    .venv/bin/python -m bench.promotion_rule            # 4 runs, about 7 min on 2 shared cores
    .venv/bin/python -m bench.promotion_rule --seeds 0,1,2,3,4,5,6,7,8,9  # the reported runs
    .venv/bin/python -m bench.promotion_rule --quick    # smoke run
"""

from __future__ import annotations

import argparse
import platform
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from bench.loop import LoopBench
from bench.loop import parse_args as loop_args
from ml.labels import CellLabel, image_key, write_cell_labels
from ml.metrics import classification_report
from ml.models import PatchClassifier

RULES = ("keep", "fine-tune", "corrections", "cross-val")
MARGIN_POINTS = 1.0  # the retraining policy's default promote margin


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0,1,2,3", help="comma-separated run seeds")
    parser.add_argument("--images", type=int, default=16, help="project (training) images")
    parser.add_argument("--test-images", type=int, default=24, help="true test images")
    parser.add_argument("--reviewed", type=int, default=8, help="images fully corrected")
    parser.add_argument("--epochs", type=int, default=5, help="active model's epochs")
    parser.add_argument("--finetune-epochs", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quick", action="store_true", help="tiny smoke-test scale")
    args = parser.parse_args(argv)
    if args.quick:
        args.seeds, args.images, args.test_images, args.reviewed = "0", 8, 8, 4
        args.epochs, args.finetune_epochs = 1, 1
    return args


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


class Run:
    """One simulated first review batch."""

    def __init__(self, args: argparse.Namespace, seed: int, work: Path) -> None:
        self.args = args
        self.seed = seed
        self.bench = LoopBench(
            loop_args(
                [
                    f"--train-images={args.images}",
                    f"--test-images={args.test_images}",
                    f"--epochs={args.epochs}",
                    f"--finetune-epochs={args.finetune_epochs}",
                    f"--threads={args.threads}",
                    f"--seed={seed}",
                ]
            ),
            work,
        )
        self.work = work
        paths = list(self.bench.train_paths)
        random.Random(seed).shuffle(paths)
        self.reviewed = paths[: args.reviewed]

    def cells_csv(self, name: str, paths: list[Path]) -> Path:
        keys = {image_key(p, self.bench.train.root) for p in paths}
        chosen = [c for k, c in self.bench.train_cells.items() if k[0] in keys]
        return write_cell_labels(
            self.work / f"{name}.csv", [CellLabel(c.image, c.row, c.col, c.label) for c in chosen]
        )

    def f1_on(self, model: PatchClassifier, paths: list[Path]) -> float:
        """F1 of ``model`` on the true cells of training images ``paths``."""
        index = {p: i for i, p in enumerate(self.bench.train_paths)}
        images = self.bench.train_images[[index[p] for p in paths]]
        predicted = self.bench.logits(model, images).argmax(-1).flatten().tolist()
        truth = []
        b = self.bench
        for p in paths:
            key = image_key(p, b.train.root)
            for r in range(b.rows):
                for c in range(b.cols):
                    truth.append(b.classes.index(b.train_cells[(key, r, c)].label))
        return classification_report(truth, predicted, b.classes).f1

    def run(self) -> dict[str, float]:
        """Each rule's change of test F1 (points) of the map it leaves serving."""
        b = self.bench
        active, active_test, _ = b.fit("active", None)
        init = self.work / "active.pt"
        corrections = self.cells_csv("all", self.reviewed)
        candidate, candidate_test, _ = b.fit("candidate", corrections, init)
        gain = 100 * (candidate_test.f1 - active_test.f1)
        reviewed = self.reviewed
        on_corrections = 100 * (self.f1_on(candidate, reviewed) - self.f1_on(active, reviewed))
        half = len(self.reviewed) // 2
        folds = [self.reviewed[:half], self.reviewed[half:]]
        cv_gains = []
        for i, fold in enumerate(folds):
            rest = [p for p in self.reviewed if p not in fold]
            model, _, _ = b.fit(f"fold{i}", self.cells_csv(f"fold{i}", rest), init)
            cv_gains.append(100 * (self.f1_on(model, fold) - self.f1_on(active, fold)))
        cross_val = statistics.mean(cv_gains)
        folds_text = ", ".join(f"{g:+.1f}" for g in cv_gains)
        print(
            f"seed {self.seed}: active test F1 {100 * active_test.f1:.1f}, candidate "
            f"{100 * candidate_test.f1:.1f} ({gain:+.1f}); gain on the corrections "
            f"{on_corrections:+.1f}, "
            f"cross-validated gain {cross_val:+.1f} (folds {folds_text})",
            flush=True,
        )
        return {
            "keep": 0.0,
            "fine-tune": gain,
            "corrections": gain if on_corrections >= MARGIN_POINTS else 0.0,
            "cross-val": gain if cross_val >= MARGIN_POINTS else 0.0,
            "promoted:corrections": float(on_corrections >= MARGIN_POINTS),
            "promoted:cross-val": float(cross_val >= MARGIN_POINTS),
        }


def summarise(runs: list[dict[str, float]]) -> None:
    print(
        f"\n== {len(runs)} runs: the map each rule leaves serving vs the active model, "
        "on true test cells (F1 points)"
    )
    print(f"{'rule':<12} {'promoted':>8} {'better':>7} {'worse':>6} {'median':>7} {'mean':>6}")
    for rule in RULES:
        promoted = [
            {"keep": 0.0, "fine-tune": 1.0}.get(rule, r.get(f"promoted:{rule}", 0.0)) for r in runs
        ]
        changes = [r[rule] for r in runs]
        better = sum(1 for p, c in zip(promoted, changes, strict=True) if p and c > 0)
        worse = sum(1 for p, c in zip(promoted, changes, strict=True) if p and c < 0)
        print(
            f"{rule:<12} {int(sum(promoted)):>5}/{len(runs):<2} {better:>7} {worse:>6} "
            f"{statistics.median(changes):+7.1f} {statistics.mean(changes):+6.1f}"
        )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    started = time.perf_counter()
    print(
        f"promotion rule bench on {cpu_model()} ({args.threads} torch threads): "
        f"{args.images} project images ({args.reviewed} fully reviewed, none set aside for "
        f"scoring), {args.test_images} test images, active model {args.epochs} epochs from "
        f"image labels, fine-tunes {args.finetune_epochs} epochs, margin {MARGIN_POINTS:g}",
        flush=True,
    )
    runs = []
    for seed in (int(s) for s in args.seeds.split(",") if s.strip()):
        with tempfile.TemporaryDirectory(prefix="seagrass-promotion-") as tmp:
            runs.append(Run(args, seed, Path(tmp)).run())
    summarise(runs)
    print(f"\ntotal wall time {time.perf_counter() - started:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
