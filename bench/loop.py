"""Human-in-the-loop benchmark: patch F1 on held-out images before and after a reviewer
corrects a share of the training cells and the model is retrained.

On a synthetic survey (a training split and a held-out split that is never trained on),
SeaFeats is trained from image labels alone (the model a project starts with). Then,
for each share (default 1 %, 5 %, 10 % of all training cells), a reviewer's corrections
are given through ``cell_labels`` (the trainers' ``--cell-labels``, exactly what the
service passes for reviewed cells) and the model is retrained as the service retrains:
``--retrain finetune`` (default) continues from the uncorrected model (train jobs'
``init: "active"``) with each reviewed cell weighted ``--reviewed-weight`` in the loss
(the service's default is 5); ``--retrain scratch`` trains again from random init.
Fine-tuning also gets a control: the same fine-tune without corrections, so the gain
of the corrections is told apart from that of the extra epochs.

Which cells the reviewer corrects, looking at the uncorrected model's predictions on
the training images: ``--pick wrong-uncertain`` (default) the cells it got wrong, least
sure first (the review queue's order); ``wrong-random`` wrong cells in random order;
``uncertain`` / ``random`` any cells (some are then confirmed rather than changed).

Target: correcting 5 % of the cells raises held-out F1 by at least 3 points over the
model trained without corrections (mean over training seeds; the spread between seeds
is large, so use several).

    .venv/bin/python -m bench.loop --seeds 0,1,2,3,4   # the reported run (~10 min)
    .venv/bin/python -m bench.loop --retrain scratch --reviewed-weight 1  # the old way
    .venv/bin/python -m bench.loop --quick            # smoke run
"""

from __future__ import annotations

import argparse
import os
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from ml.imageio import find_images
from ml.labels import CellLabel, image_key, read_cell_label_rows, write_cell_labels
from ml.metrics import Report, classification_report
from ml.models import PatchClassifier
from ml.options import REVIEWED_WEIGHT
from ml.patches import load_whole_image, normalize
from ml.synthetic import make_survey
from ml.training.seafeats import load_cell_grid, train_seafeats


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train-images", type=int, default=48)
    parser.add_argument("--test-images", type=int, default=96, help="held-out images")
    parser.add_argument("--rows", type=int, default=3)
    parser.add_argument("--cols", type=int, default=4)
    parser.add_argument("--patch-size", type=int, default=32, help="cell size in px")
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument(
        "--encoder-lr", type=float, default=1e-3, help="encoder lr (strong cell labels train it)"
    )
    parser.add_argument("--batch-size", type=int, default=8, help="images per step")
    parser.add_argument(
        "--shares", default="0.01,0.05,0.10", help="shares of training cells corrected"
    )
    parser.add_argument(
        "--pick",
        choices=("wrong-uncertain", "wrong-random", "uncertain", "random"),
        default="wrong-uncertain",
        help="which cells the reviewer corrects (see LoopBench.ranked_cells)",
    )
    parser.add_argument(
        "--retrain",
        choices=("finetune", "scratch"),
        default="finetune",
        help="finetune: continue from the uncorrected model, as the service's automatic "
        "retraining does; scratch: train again from random init",
    )
    parser.add_argument(
        "--review-prior",
        type=float,
        default=None,
        help="reviewed cells sharpen the class templates (prior in cells; default off)",
    )
    parser.add_argument("--finetune-epochs", type=int, default=None, help="default: --epochs")
    parser.add_argument(
        "--finetune-lr",
        type=float,
        default=1e-4,
        help="head and encoder lr when fine-tuning (the trainers' default lr, which the "
        "service's fine-tunes use; the base model trains at --lr to be quick on a CPU)",
    )
    parser.add_argument(
        "--reviewed-weight",
        type=float,
        default=REVIEWED_WEIGHT,
        help="loss weight of a reviewed cell (default: the train jobs')",
    )
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--seeds", default=None, help="comma-separated training seeds: runs each, reports the mean"
    )
    parser.add_argument("--workdir", default=None, help="keep data and models here")
    parser.add_argument("--quick", action="store_true", help="tiny smoke-test scale")
    args = parser.parse_args(argv)
    if args.quick:
        args.train_images, args.test_images, args.epochs = 12, 8, 2
    return args


CONTROL = "fine-tuned, none"


class LoopBench:
    def __init__(self, args: argparse.Namespace, work: Path) -> None:
        self.args = args
        self.work = work
        self.rows, self.cols, self.p = args.rows, args.cols, args.patch_size
        grid = {"rows": self.rows, "cols": self.cols, "cell_size": (self.p, self.p)}
        self.train = make_survey(work / "train", images=args.train_images, seed=1, **grid)
        self.test = make_survey(work / "held_out", images=args.test_images, seed=2, **grid)
        self.classes = list(self.train.classes)
        self.test_paths = find_images(self.test.root)
        self.truth, _ = load_cell_grid(
            self.test.cells_csv, self.test_paths, self.test.root, self.classes, self.rows, self.cols
        )
        self.test_images = self._stack(self.test_paths)
        self.train_paths = find_images(self.train.root)
        self.train_images = self._stack(self.train_paths)
        self.train_cells = {
            (c.image, c.row, c.col): c for c in read_cell_label_rows(self.train.cells_csv)
        }

    def _stack(self, paths: list[Path]) -> torch.Tensor:
        return torch.stack([load_whole_image(p, self.rows, self.cols, self.p) for p in paths])

    @torch.no_grad()
    def logits(self, model: PatchClassifier, images: torch.Tensor) -> torch.Tensor:
        model.eval()
        return model.forward_grid(normalize(images), self.rows, self.cols).float()

    def fit(
        self, name: str, cell_labels: Path | None, init: Path | None = None
    ) -> tuple[PatchClassifier, Report, float]:
        started = time.perf_counter()
        epochs, lr, encoder_lr = self.args.epochs, self.args.lr, self.args.encoder_lr
        if init is not None and self.args.finetune_epochs is not None:
            epochs = self.args.finetune_epochs
        if init is not None and self.args.finetune_lr is not None:
            lr = encoder_lr = self.args.finetune_lr
        bundle = train_seafeats(
            self.train.root,
            out=self.work / f"{name}.pt",
            init=init if init is not None else "random",
            backbone="resnet18",  # the network docs/benchmarks.md's loop figures were measured on
            epochs=epochs,
            reviewed_weight=self.args.reviewed_weight,
            review_prior=self.args.review_prior,
            lr=lr,
            encoder_lr=encoder_lr,
            batch_size=self.args.batch_size,
            patch_size=self.p,
            rows=self.rows,
            cols=self.cols,
            seed=self.args.seed,
            num_threads=self.args.threads,
            label_features="patch",
            cell_labels=cell_labels,
        )
        seconds = time.perf_counter() - started
        predicted = self.logits(bundle.model, self.test_images).argmax(-1)
        report = classification_report(
            self.truth.flatten().numpy(), predicted.flatten().numpy(), self.classes
        )
        return bundle.model, report, seconds

    def ranked_cells(self, model: PatchClassifier) -> list[tuple[str, int, int]]:
        """Training cells in the order a reviewer would correct them.

        The reviewer looks at the uncorrected model's predictions on the training
        images; ``wrong-*`` picks only cells it got wrong (a correction changes a
        label), ``uncertain`` and ``random`` any cell (some are confirmed, not changed).
        """
        keys = [image_key(p, self.train.root) for p in self.train_paths]
        cells = [(k, r, c) for k in keys for r in range(self.rows) for c in range(self.cols)]
        probs = self.logits(model, self.train_images).softmax(-1).flatten(0, 2)
        entropy = -(probs * probs.clamp_min(1e-12).log()).sum(-1)
        order = list(range(len(cells)))
        if self.args.pick.endswith("random"):
            random.Random(self.args.seed).shuffle(order)
        else:
            order = torch.argsort(entropy, descending=True, stable=True).tolist()
        if self.args.pick.startswith("wrong"):
            predicted = [self.classes[i] for i in probs.argmax(-1).tolist()]
            order = [i for i in order if predicted[i] != self.train_cells[cells[i]].label]
            print(
                f"\nthe uncorrected model is wrong on {len(order)} of {len(cells)} training cells"
            )
        return [cells[i] for i in order]

    def run(self) -> dict[str, float]:
        shares = [float(s) for s in self.args.shares.split(",") if s.strip()]
        base_model, base, base_s = self.fit("no_corrections", None)
        rows: list[tuple[str, int, Report, float]] = [("no corrections", 0, base, base_s)]
        print(f"\n== no corrections ({base_s:.0f} s)\n{base.format_table()}", flush=True)
        init = self.work / "no_corrections.pt" if self.args.retrain == "finetune" else None
        if init is not None:
            # The control: the same extra training without corrections, so a gain is the
            # corrections' and not the extra epochs'.
            _, control, control_s = self.fit("finetuned_no_corrections", None, init)
            rows.append(("fine-tuned, none", 0, control, control_s))
            print(
                f"\n== fine-tuned without corrections ({control_s:.0f} s)\n{control.format_table()}"
            )
        ranked = self.ranked_cells(base_model)
        for share in shares:
            total = len(self.train_paths) * self.rows * self.cols
            count = min(len(ranked), max(1, round(share * total)))
            chosen = [self.train_cells[key] for key in ranked[:count]]
            csv = write_cell_labels(
                self.work / f"corrected_{share:g}.csv",
                [CellLabel(c.image, c.row, c.col, c.label) for c in chosen],
            )
            name = f"{100 * share:g} % corrected"
            _, report, seconds = self.fit(f"corrected_{share:g}", csv, init)
            rows.append((name, count, report, seconds))
            print(f"\n== {name}: {count} cells ({seconds:.0f} s)\n{report.format_table()}")
        self.summary(rows, base)
        return {name: report.f1 for name, _, report, _ in rows}

    def summary(self, rows: list[tuple[str, int, Report, float]], base: Report) -> None:
        total = len(self.train_paths) * self.rows * self.cols
        control = next((r for n, _, r, _ in rows if n == CONTROL), None)
        print(
            f"\n== Held-out patch F1 (%) after correcting training cells "
            f"({self.args.pick} cells first; {total} training cells; retrain {self.args.retrain})"
        )
        header = " ".join(f"{c[:8]:>8}" for c in self.classes)
        columns = f"{'overall':>8}  {'binary':>7}  {'gain':>6}  {'vs ctrl':>7}  {'s':>4}"
        print(f"{'run':<18} {'cells':>6}  {header}  {columns}")
        for name, count, report, seconds in rows:
            per_class = " ".join(f"{100 * s.f1:8.1f}" for s in report.per_class)
            gain = 100 * (report.f1 - base.f1)
            versus = f"{100 * (report.f1 - control.f1):+7.1f}" if control else f"{'':>7}"
            print(
                f"{name:<18} {count:>6}  {per_class}  {100 * report.f1:8.1f}  "
                f"{100 * report.presence_f1:7.1f}  {gain:+6.1f}  {versus}  {seconds:4.0f}"
            )
        five = [r for n, _, r, _ in rows if n.startswith("5 %")]
        if five:
            gain = 100 * (five[0].f1 - base.f1)
            print(f"\n5 % corrected vs none: {gain:+.1f} F1 points (target >= +3)")
            if control is not None:
                print(
                    f"5 % corrected vs fine-tuned without corrections: "
                    f"{100 * (five[0].f1 - control.f1):+.1f} F1 points"
                )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    started = time.perf_counter()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"loop benchmark: {args.train_images} training / {args.test_images} held-out images, "
        f"{args.rows}x{args.cols} grid of {args.patch_size} px cells, SeaFeats random init, "
        f"retrain {args.retrain} at lr {args.finetune_lr:g} "
        f"(reviewed weight {args.reviewed_weight:g}, "
        f"review prior {args.review_prior}), "
        f"{args.epochs} epochs, lr {args.lr:g} (encoder {args.encoder_lr:g}), seed {args.seed}, "
        f"pick {args.pick}, torch threads {torch.get_num_threads()}, load average {load:.1f}",
        flush=True,
    )
    seeds = [int(x) for x in args.seeds.split(",")] if args.seeds else [args.seed]
    runs: list[dict[str, float]] = []
    for seed in seeds:
        args.seed = seed
        print(f"\n######## training seed {seed}", flush=True)
        if args.workdir:
            work = Path(args.workdir) / f"seed_{seed}"
            work.mkdir(parents=True, exist_ok=True)
            runs.append(LoopBench(args, work).run())
        else:
            with tempfile.TemporaryDirectory(prefix="seagrass-loop-") as tmp:
                runs.append(LoopBench(args, Path(tmp)).run())
    if len(runs) > 1:
        print(f"\n== Mean over seeds {seeds}: held-out overall F1 and gain (points)")
        for name in runs[0]:
            f1s = [100 * r[name] for r in runs]
            gains = [100 * (r[name] - r["no corrections"]) for r in runs]
            line = (
                f"{name:<18} F1 {statistics.mean(f1s):6.1f}   gain {statistics.mean(gains):+6.1f}"
                f" (per seed {', '.join(f'{g:+.1f}' for g in gains)})"
            )
            if CONTROL in runs[0]:
                versus = [100 * (r[name] - r[CONTROL]) for r in runs]
                line += f"   vs control {statistics.mean(versus):+6.1f}"
            print(line)
        five = next((n for n in runs[0] if n.startswith("5 %")), None)
        if five is not None:
            gains = [100 * (r[five] - r["no corrections"]) for r in runs]
            mean = statistics.mean(gains)
            spread = statistics.stdev(gains) / len(gains) ** 0.5
            verdict = "met" if mean >= 3.0 else "NOT met"
            print(
                f"\n5 % corrected vs none, mean over {len(gains)} seeds: {mean:+.1f} "
                f"(standard error {spread:.1f}) F1 points; target >= +3: {verdict}"
            )
    print(f"\ntotal wall time {time.perf_counter() - started:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
