"""How good are the training labels each template rule gives, before any training.

SeaFeats trains on pseudo-labels that class templates give the cells of its training
images. This bench encodes the training survey of each bench (``bench.recipes``'
photographic and procedural ones) with an initial encoder (by default the packaged
ImageNet EfficientNet-Lite0 the service starts from), applies each template rule, and
scores the pseudo-labels against the true cells: class-weighted F1, binary F1
(seagrass vs background), and the share of true seagrass cells called background
(``sg->bg``), the error that makes a map under-call cover, and the share of true
background cells called seagrass (``bg->sg``), the error that makes it over-call.
Seconds per bench, so a rule can be screened here before it is trained with
``bench.recipes``.

    .venv/bin/python -m bench.pseudo_labels
    .venv/bin/python -m bench.pseudo_labels --bench procedural --rules paper,refined
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import torch

from bench.recipes import build_bench
from ml.device import cpu_model
from ml.metrics import classification_report
from ml.options import SEAFEATS_LABEL_FEATURES
from ml.training.initial import initial_model
from ml.training.seafeats import load_cell_grid, load_labelled_images
from ml.training.seafeats_labels import extract_cell_features, pseudo_label_cells

CPU = torch.device("cpu")


@dataclass(frozen=True)
class Rule:
    about: str
    rounds: int = 0
    tag_rule: str = "every"


RULES: dict[str, Rule] = {
    "paper": Rule("the paper's image-level templates"),
    "refined": Rule("templates rebuilt from the cells each label claims (20 rounds)", 20),
    "refined-1": Rule("one rebuild of the templates", 1),
    "refined-present": Rule(
        "refined, an image's tag read as 'this class is present'", 20, "present"
    ),
}


def score_rules(
    bench: str, work: Path, rules: list[str], *, init: str, backbone: str, train_images: int
) -> list[str]:
    data = build_bench(bench, work, train_images=train_images, test_images=40)
    survey = data.train
    classes, images, _ = load_labelled_images(
        survey.root,
        classes=list(survey.classes),
        rows=survey.rows,
        cols=survey.cols,
        patch_size=data.patch_size,
        cell_labels=None,
    )
    truth, _ = load_cell_grid(
        survey.cells_csv, images.paths, survey.root, classes, survey.rows, survey.cols
    )
    torch.manual_seed(0)
    model, _ = initial_model(init, classes, backbone)
    features = extract_cell_features(
        model, images.images, survey.rows, survey.cols, CPU, mode=SEAFEATS_LABEL_FEATURES
    )
    mask = truth >= 0
    seagrass = mask & (truth > 0)
    lines = []
    for name in rules:
        rule = RULES[name]
        labels, _ = pseudo_label_cells(
            features,
            images.labels,
            images.reviewed,
            len(classes),
            None,
            refine_rounds=rule.rounds,
            tag_rule=rule.tag_rule,
        )
        report = classification_report(truth[mask].numpy(), labels[mask].numpy(), classes)
        missed = float((labels[seagrass] == 0).float().mean())
        invented = float((labels[mask & (truth == 0)] > 0).float().mean())
        lines.append(
            f"{bench:<13} {name:<18} F1 {100 * report.f1:5.1f}  binary "
            f"{100 * report.presence_f1:5.1f}  sg->bg {100 * missed:5.1f} %  "
            f"bg->sg {100 * invented:5.1f} %"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", default="photographic,procedural", help="comma-separated")
    parser.add_argument("--rules", default=",".join(RULES), help="comma-separated")
    parser.add_argument("--init", default="imagenet", help="random, imagenet or a file")
    parser.add_argument("--backbone", default="efficientnet_lite0")
    parser.add_argument("--train-images", type=int, default=64)
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/seagrass-recipes"))
    args = parser.parse_args(argv)
    rules = [r for r in args.rules.split(",") if r]
    unknown = [r for r in rules if r not in RULES]
    if unknown:
        raise SystemExit(f"unknown rules {unknown}: {', '.join(RULES)}")
    args.workdir.mkdir(parents=True, exist_ok=True)
    print(f"pseudo-labels of the training survey from init {args.init}; {cpu_model()}")
    for bench in args.bench.split(","):
        for line in score_rules(
            bench,
            args.workdir,
            rules,
            init=args.init,
            backbone=args.backbone,
            train_images=args.train_images,
        ):
            print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
