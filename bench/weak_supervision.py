"""Weak supervision benchmark: image labels alone vs the naive baseline vs full labels.

Generates a synthetic survey (train and test splits), then trains and scores, in one
run: the naive baseline (every cell gets its image's label), SeaFeats from a random
init, a SimCLR pretext, SeaFeats from the SimCLR encoder under both pseudo-label rules
(threshold 0.6 as in the reference code, and template comparison alone), a fully
supervised upper bound (same architecture, init and schedule, every true cell label
given through ``cell_labels``), and SeaCLIP plus the ensemble when CLIP weights are
available locally (``--clip-pretrained PATH``). Prints tables shaped like the paper's
Table 1 (per-class P/R/F1, overall weighted F1, binary F1) and wall time per trainer.

    .venv/bin/python -m bench.weak_supervision            # the default scale
    .venv/bin/python -m bench.weak_supervision --quick    # a smoke run, about a minute
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from ml.imageio import find_images
from ml.labels import read_cell_labels
from ml.metrics import Report, classification_report
from ml.models import PAPER_BACKBONE, PatchClassifier
from ml.patches import load_grid_patches, load_whole_image, normalize
from ml.synthetic import make_survey
from ml.training.seafeats import load_cell_grid, train_seafeats
from ml.training.simclr import train_simclr

CPU = torch.device("cpu")
# Table 1 of the paper is about its network, from random init unless a recipe says.
PAPER = PAPER_BACKBONE


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train-images", type=int, default=48)
    parser.add_argument("--test-images", type=int, default=32)
    parser.add_argument("--rows", type=int, default=3)
    parser.add_argument("--cols", type=int, default=4)
    parser.add_argument("--patch-size", type=int, default=32, help="cell size in px")
    parser.add_argument("--epochs", type=int, default=15, help="SeaFeats / supervised epochs")
    parser.add_argument("--simclr-epochs", type=int, default=15)
    parser.add_argument("--simclr-batch", type=int, default=64)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument(
        "--encoder-lr", type=float, default=1e-4, help="weak runs' encoder lr (default 1e-4)"
    )
    parser.add_argument(
        "--label-features",
        choices=("whole", "patch"),
        default="patch",
        help="how cells are encoded for templates (default patch: at 32 px cells the "
        "whole-image receptive field mixes neighbouring cells)",
    )
    parser.add_argument("--batch-size", type=int, default=8, help="images per SeaFeats step")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workdir", default=None, help="keep data and models here")
    parser.add_argument("--clip-model", default="ViT-B-32")
    parser.add_argument("--clip-pretrained", default=None, help="local CLIP checkpoint")
    parser.add_argument("--quick", action="store_true", help="tiny smoke-test scale")
    args = parser.parse_args(argv)
    if args.quick:
        args.train_images, args.test_images = 8, 8
        args.epochs, args.simclr_epochs = 2, 2
    return args


class Bench:
    def __init__(self, args: argparse.Namespace, work: Path) -> None:
        self.args = args
        self.work = work
        self.rows, self.cols, self.p = args.rows, args.cols, args.patch_size
        size = (self.p, self.p)
        grid = {"rows": self.rows, "cols": self.cols, "cell_size": size}
        self.train = make_survey(work / "train", images=args.train_images, seed=1, **grid)
        self.test = make_survey(work / "test", images=args.test_images, seed=2, **grid)
        self.classes = list(self.train.classes)
        self.test_paths = find_images(self.test.root)
        self.truth, _ = load_cell_grid(
            self.test.cells_csv,
            self.test_paths,
            self.test.root,
            self.classes,
            self.rows,
            self.cols,
        )
        self.test_images = torch.stack(
            [load_whole_image(p, self.rows, self.cols, self.p) for p in self.test_paths]
        )
        self.test_labels = torch.tensor(
            [self.classes.index(p.parent.name) for p in self.test_paths]
        )
        self.train_truth = read_cell_labels(self.train.cells_csv, self.classes)
        self.results: list[tuple[str, Report, float, str]] = []

    # ---------------------------------------------------------------- scoring

    def score(self, name: str, predicted: torch.Tensor, seconds: float, note: str = "") -> Report:
        report = classification_report(
            self.truth.flatten().numpy(), predicted.flatten().numpy(), self.classes
        )
        self.results.append((name, report, seconds, note))
        print(f"\n== {name}  ({seconds:.0f} s){'  ' + note if note else ''}")
        print(report.format_table(), flush=True)
        return report

    @torch.no_grad()
    def grid_logits(self, model: PatchClassifier) -> torch.Tensor:
        model.eval()
        return model.forward_grid(normalize(self.test_images), self.rows, self.cols).float()

    @torch.no_grad()
    def patch_logits(self, model: PatchClassifier) -> torch.Tensor:
        model.eval()
        patches = torch.stack(
            [load_grid_patches(p, self.rows, self.cols, self.p) for p in self.test_paths]
        )
        n = patches.shape[0]
        logits = model(normalize(patches.flatten(0, 1))).float()
        return logits.view(n, self.rows, self.cols, -1)

    def pseudo_label_hook(self, accuracy: list[float]) -> Callable[..., None]:
        """Records how many cells of seagrass images got their true label each epoch."""

        def hook(epoch: int, pseudo: torch.Tensor, keys: list[str]) -> None:
            truth = torch.tensor(
                [
                    [
                        [self.train_truth[k][(r, c)] for c in range(self.cols)]
                        for r in range(self.rows)
                    ]
                    for k in keys
                ]
            )
            seagrass = torch.tensor([not k.startswith("Background/") for k in keys])
            mask = seagrass[:, None, None].expand_as(truth)
            accuracy.append(float((pseudo[mask] == truth[mask]).float().mean()))

        return hook

    # ---------------------------------------------------------------- trainers

    def seafeats(self, name: str, **kwargs: Any) -> Any:
        accuracy: list[float] = []
        kwargs.setdefault("encoder_lr", self.args.encoder_lr)
        kwargs.setdefault("init", "random")
        kwargs.setdefault("label_features", self.args.label_features)
        started = time.perf_counter()
        bundle = train_seafeats(
            self.train.root,
            out=self.work / f"{name.replace(' ', '_')}.pt",
            backbone=PAPER,
            epochs=self.args.epochs,
            lr=self.args.lr,
            batch_size=self.args.batch_size,
            patch_size=self.p,
            rows=self.rows,
            cols=self.cols,
            seed=self.args.seed,
            num_threads=self.args.threads,
            pseudo_label_hook=self.pseudo_label_hook(accuracy),
            **kwargs,
        )
        seconds = time.perf_counter() - started
        note = ""
        if "cell_labels" not in kwargs:
            note = (
                f"pseudo-label accuracy on seagrass images: first epoch {100 * accuracy[0]:.1f}%, "
                f"last {100 * accuracy[-1]:.1f}%"
            )
            if bundle.meta.provenance.get("collapsed"):
                note += "  [COLLAPSE detected]"
        logits = self.grid_logits(bundle.model)
        self.score(name, logits.argmax(-1), seconds, note)
        return bundle, logits

    def run(self) -> None:
        args = self.args
        self.score("Naive baseline", self.test_labels[:, None, None].expand_as(self.truth), 0.0)
        self.seafeats("SeaFeats random init", threshold=None)

        started = time.perf_counter()
        encoder = self.work / "simclr.pt"
        train_simclr(
            self.train.root,
            out=encoder,
            backbone=PAPER,
            epochs=args.simclr_epochs,
            batch_size=args.simclr_batch,
            patch_size=self.p,
            rows=self.rows,
            cols=self.cols,
            seed=args.seed,
            num_threads=args.threads,
        )
        simclr_s = time.perf_counter() - started
        print(f"\n== SimCLR pretext: {simclr_s:.0f} s", flush=True)
        self.simclr_s = simclr_s

        self.seafeats("SeaFeats SimCLR, threshold 0.6", init=encoder, threshold=0.6)
        _, seafeats_logits = self.seafeats(
            "SeaFeats SimCLR, templates only", init=encoder, threshold=None
        )
        # The upper bound fine-tunes the encoder at the full rate: true labels do not
        # depend on the features, so nothing drifts (this is the stronger bound).
        self.seafeats(
            "Supervised upper bound",
            init=encoder,
            cell_labels=self.train.cells_csv,
            encoder_lr=args.lr,
        )
        self.clip(seafeats_logits)
        self.summary()

    def clip(self, seafeats_logits: torch.Tensor) -> None:
        args = self.args
        if args.clip_pretrained is None or not Path(args.clip_pretrained).is_file():
            reason = (
                "no --clip-pretrained file given"
                if args.clip_pretrained is None
                else f"{args.clip_pretrained} not found"
            )
            print(f"\n== SeaCLIP and ensemble: skipped ({reason}; no CLIP weights offline)")
            return
        try:
            from ml.clip.loader import load_clip
            from ml.clip.prompts import default_prompts
            from ml.clip.pseudo_label import pseudo_label, write_pseudo_labels
            from ml.ensemble import ensemble_logits
            from ml.training.seaclip import train_seaclip
        except ImportError as exc:
            print(f"\n== SeaCLIP and ensemble: skipped (SeaCLIP code unavailable: {exc})")
            return
        started = time.perf_counter()
        clip = load_clip(args.clip_model, args.clip_pretrained)
        prompts = default_prompts(self.classes)
        labels = pseudo_label(
            self.train.root,
            clip=clip,
            prompts=prompts,
            rows=self.rows,
            cols=self.cols,
            classes=self.classes,
        )
        csv_path = write_pseudo_labels(self.work / "clip_cells.csv", labels, prompts)
        bundle = train_seaclip(
            self.train.root,
            pseudo_labels=csv_path,
            out=self.work / "seaclip.pt",
            backbone=PAPER,
            init="random",
            epochs=args.epochs,
            lr=args.lr,
            batch_size=32,
            patch_size=self.p,
            rows=self.rows,
            cols=self.cols,
            seed=args.seed,
            num_threads=args.threads,
        )
        seconds = time.perf_counter() - started
        seaclip_logits = self.patch_logits(bundle.model)
        self.score("SeaCLIP", seaclip_logits.argmax(-1), seconds)
        flat = [seafeats_logits.flatten(0, 2), seaclip_logits.flatten(0, 2)]
        probs = ensemble_logits(flat).view(seafeats_logits.shape)
        self.score("Ensemble (SeaFeats + SeaCLIP)", probs.argmax(-1), 0.0)

    def summary(self) -> None:
        names = [name for name, *_ in self.results]
        width = max(len(n) for n in names)
        header = " ".join(f"{c[:8]:>8}" for c in self.classes)
        print("\n== Summary: per-class F1, overall (support-weighted) F1, binary F1 (%)")
        print(f"{'model':<{width}}  {header}  {'overall':>8}  {'binary':>8}  {'wall s':>7}")
        for name, report, seconds, _ in self.results:
            per_class = " ".join(f"{100 * s.f1:8.1f}" for s in report.per_class)
            print(
                f"{name:<{width}}  {per_class}  {100 * report.f1:8.1f}  "
                f"{100 * report.presence_f1:8.1f}  {seconds:7.0f}"
            )
        print(f"(SimCLR pretext: {self.simclr_s:.0f} s, counted in neither row)")
        by_name = {name: report.f1 for name, report, *_ in self.results}
        naive = by_name["Naive baseline"]
        best = by_name["SeaFeats SimCLR, templates only"]
        upper = by_name["Supervised upper bound"]
        print(
            f"\nSeaFeats (SimCLR, templates only) vs naive: {100 * (best - naive):+.1f} F1 "
            f"points (target >= +8); vs supervised upper bound: {100 * (best - upper):+.1f} "
            "(target >= -5)"
        )


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    started = time.perf_counter()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"weak supervision benchmark: {args.train_images} train / {args.test_images} test "
        f"images, {args.rows}x{args.cols} grid of {args.patch_size} px cells, "
        f"{args.epochs} epochs (SimCLR {args.simclr_epochs}), lr {args.lr:g}, "
        f"batch {args.batch_size} images, encoder lr {args.encoder_lr:g} (weak runs), "
        f"label features {args.label_features}, torch threads {torch.get_num_threads()}, "
        f"load average {load:.1f}",
        flush=True,
    )
    if args.workdir:
        work = Path(args.workdir)
        work.mkdir(parents=True, exist_ok=True)
        Bench(args, work).run()
    else:
        with tempfile.TemporaryDirectory(prefix="seagrass-bench-") as tmp:
            Bench(args, Path(tmp)).run()
    print(f"\ntotal wall time {time.perf_counter() - started:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
