"""SeaFeats: a patch classifier trained from image-level labels alone (paper section 3).

Whole images go through the encoder once; layer-4 features are pooled per grid cell.
Before every epoch the L2-normalised cell features of all training images are averaged
per image-level class into templates (background included). During the epoch each
cell of an image labelled c is pseudo-labelled background when it is closer to the
background template than to c's (and, optionally, when its similarity to background
exceeds ``threshold``, as in the reference code), else c; cells of background images
are background. Reviewed cells (``cell_labels``) keep their reviewed label instead of
the template guess. The loss is class-weighted cross-entropy.

Known trap: the ``threshold`` rule assumes a pretrained encoder. A randomly
initialised ResNet-18 gives nearly parallel features (cosine about 0.99), so any
threshold below that marks every cell background and training collapses. The run
detects that (nearly all cells of seagrass images pseudo-labelled background),
reports it through progress and records it in the bundle's provenance.

Two settings matter on CPU-sized runs (measured in bench/weak_supervision.py): the
encoder's learning rate (``encoder_lr``; the pseudo-labels come from the encoder being
trained, and a fast encoder drifts until every cell looks like its image's class) and
how cells are encoded for the templates (``label_features``: at 32-64 px cells the
whole-image pass mixes neighbouring cells into each cell's feature; encoding each
cell alone avoids that).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from ml.augment import flip_grid, strong_whole_image
from ml.bundle import ModelBundle, load_bundle, new_bundle, save_bundle
from ml.classes import parse_class_weights
from ml.datasets import scan_labelled_folder
from ml.errors import SeagrassError, TrainingError
from ml.imageio import find_images
from ml.labels import image_key, match_images, read_cell_labels
from ml.losses import (
    class_templates,
    refine_pseudo_labels,
    weighted_cross_entropy,
)
from ml.metrics import classification_report
from ml.models import PatchClassifier
from ml.patches import load_many, load_whole_image, normalize
from ml.training.checkpoint import checkpoint_path_for, run_epochs
from ml.training.config import SeaFeatsConfig, Validation, validation_files, with_overrides
from ml.training.initial import initial_model
from ml.training.progress import ProgressCallback, Reporter
from ml.training.provenance import build_provenance
from ml.training.runtime import (
    autocast,
    grad_scaler,
    optimizer_step,
    place_model,
    resolve_device,
    seed_everything,
    torch_threads,
)
from ml.training.state import TrainState

# By default the encoder never fine-tunes faster than this (the paper uses 1e-5 for
# everything over 150 epochs; the weak-supervision bench, at CPU scale and 15 epochs,
# keeps 94-98 % pseudo-label accuracy at 1e-4 while 1e-3 drifts to the naive labels).
ENCODER_LR_CAP = 1e-4
# Share of the cells of seagrass images pseudo-labelled background that means collapse.
COLLAPSE_SHARE = 0.95
COLLAPSE_EXPLANATION = (
    "pseudo-labelling collapsed: {share:.0%} of the cells of seagrass images became "
    "background at epoch {epoch}. The similarity threshold rule ({threshold}) assumes a "
    "pretrained encoder, whose features separate classes; a randomly initialised or "
    "briefly trained encoder gives nearly parallel features, so the background "
    "similarity exceeds the threshold everywhere. Use threshold None (template "
    "comparison only) or a pretrained init (init 'imagenet' or a SimCLR encoder file)."
)


@dataclass
class LabelledImages:
    """Whole-image tensors of a labelled folder and what is known about their cells."""

    paths: list[Path]
    keys: list[str]
    images: torch.Tensor  # (N, 3, rows*p, cols*p) uint8
    labels: torch.Tensor  # (N,) image-level class index
    reviewed: torch.Tensor  # (N, rows, cols) class index, -1 where not reviewed


def load_cell_grid(
    csv_path: str | Path,
    paths: list[Path],
    root: str | Path,
    classes: list[str],
    rows: int,
    cols: int,
) -> tuple[torch.Tensor, list[str]]:
    """(N, rows, cols) class indices from a cells CSV (-1: not given); unmatched keys."""
    labels = read_cell_labels(csv_path, classes)
    matched, missing = match_images(labels.keys(), paths, root)
    position = {path: i for i, path in enumerate(paths)}
    grid = torch.full((len(paths), rows, cols), -1, dtype=torch.long)
    for key, path in matched.items():
        for (row, col), label in labels[key].items():
            if row >= rows or col >= cols:
                raise SeagrassError(
                    f"{csv_path}: cell row {row} col {col} of {key} is outside the "
                    f"{rows} x {cols} grid"
                )
            grid[position[path], row, col] = label
    return grid, missing


def load_labelled_images(
    data_dir: str | Path,
    *,
    classes: list[str] | None,
    rows: int,
    cols: int,
    patch_size: int | None,
    cell_labels: str | Path | None,
    reporter: Reporter | None = None,
) -> tuple[list[str], LabelledImages, list[str]]:
    """Scan ``DIR/<Class>/`` and decode every image; returns classes, data, warnings."""
    found_classes, records = scan_labelled_folder(data_dir, classes)
    index = {name: i for i, name in enumerate(found_classes)}
    paths = [record.path for record in records]
    warnings: list[str] = []

    def on_image(done: int, total: int) -> None:
        if reporter is not None:
            reporter(
                epoch=0,
                epochs=1,
                step=0,
                steps=1,
                stage="load",
                message=f"loaded {done}/{total} images",
            )

    images = torch.stack(
        load_many(paths, lambda p: load_whole_image(p, rows, cols, patch_size), on_image)
    )
    labels = torch.tensor([index[str(record.label)] for record in records], dtype=torch.long)
    reviewed = torch.full((len(paths), rows, cols), -1, dtype=torch.long)
    if cell_labels is not None:
        reviewed, missing = load_cell_grid(cell_labels, paths, data_dir, found_classes, rows, cols)
        if missing:
            warnings.append(
                f"{len(missing)} image(s) in {cell_labels} are not in the training data "
                f"(first: {missing[0]}); their cells are ignored"
            )
    keys = [image_key(path, data_dir) for path in paths]
    return found_classes, LabelledImages(paths, keys, images, labels, reviewed), warnings


@torch.no_grad()
def extract_cell_features(
    model: PatchClassifier,
    images: torch.Tensor,
    rows: int,
    cols: int,
    device: torch.device,
    batch_size: int = 8,
    mode: str = "whole",
) -> torch.Tensor:
    """L2-normalised encoder features of every cell, (N, rows, cols, 512), eval mode.

    ``mode`` "whole" pools the whole-image feature map per cell (the paper's way);
    "patch" encodes each cell alone (its tile of the resized image), which keeps
    neighbouring cells out of a cell's feature when cells are only a few dozen pixels
    and layer 4's receptive field spans several of them.
    """
    was_training = model.training
    model.eval()
    chunks = []
    n, _, height, width = images.shape
    for start in range(0, n, batch_size):
        batch = normalize(images[start : start + batch_size].to(device))
        with autocast(device):
            if mode == "patch":
                b, ph, pw = batch.shape[0], height // rows, width // cols
                tiles = batch.view(b, 3, rows, ph, cols, pw).permute(0, 2, 4, 1, 3, 5)
                pooled = model.patch_features(tiles.reshape(b * rows * cols, 3, ph, pw))
                features = pooled.view(b, rows, cols, -1)
            else:
                features = model.grid_features(batch, rows, cols)
        chunks.append(F.normalize(features.float(), dim=-1).cpu())
    model.train(was_training)
    return torch.cat(chunks)


@torch.no_grad()
def predict_cells(
    model: PatchClassifier,
    images: torch.Tensor,
    rows: int,
    cols: int,
    device: torch.device,
    batch_size: int = 8,
) -> torch.Tensor:
    """Predicted class of every cell by the whole-image path, (N, rows, cols)."""
    was_training = model.training
    model.eval()
    chunks = []
    for start in range(0, images.shape[0], batch_size):
        batch = normalize(images[start : start + batch_size].to(device))
        with autocast(device):
            logits = model.forward_grid(batch, rows, cols)
        chunks.append(logits.float().argmax(dim=-1).cpu())
    model.train(was_training)
    return torch.cat(chunks)


def pseudo_label_cells(
    features: torch.Tensor,
    image_labels: torch.Tensor,
    reviewed: torch.Tensor,
    num_classes: int,
    threshold: float | None,
    templates: torch.Tensor | None = None,
    review_prior: float | None = None,
    refine_rounds: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pseudo-labels (N, rows, cols) and templates (C, D) for cell features (N, r, c, D).

    Templates average all cells per image-level class; with ``refine_rounds`` they are
    then rebuilt from the cells each label claims until the labels settle (see
    :func:`ml.losses.refine_pseudo_labels`). Reviewed cells keep their
    reviewed label instead of the template guess; with ``review_prior`` they also
    sharpen the templates (see :func:`blend_reviewed_templates`), so a review corrects
    the cells that look like it too. Without it a review changes exactly the reviewed
    cells.
    """
    n, rows, cols, dim = features.shape
    per_cell_image = image_labels[:, None, None].expand(n, rows, cols)
    flat = features.reshape(-1, dim)
    if templates is None:
        templates, _ = class_templates(flat, per_cell_image.reshape(-1), num_classes)
        if review_prior is not None and bool((reviewed >= 0).any()):
            templates = blend_reviewed_templates(
                templates, flat, reviewed.reshape(-1), num_classes, review_prior
            )
    labels, templates = refine_pseudo_labels(
        flat,
        per_cell_image.reshape(-1),
        templates,
        rounds=refine_rounds,
        threshold=threshold,
        fixed=reviewed.reshape(-1),
    )
    return labels.view(n, rows, cols), templates


def mark_reviewed(labels: torch.Tensor, reviewed: torch.Tensor, num_classes: int) -> torch.Tensor:
    """Labels (B, rows, cols) with reviewed cells shifted by +num_classes, so the mark
    travels with its cell through flips and scaling; :func:`split_marked` undoes it.
    Labels of -1 (no label) stay -1."""
    return torch.where(labels >= 0, labels + num_classes * (reviewed >= 0), labels)


def split_marked(grid: torch.Tensor, num_classes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(labels, reviewed mask) from a :func:`mark_reviewed` grid."""
    is_reviewed = grid >= num_classes
    return torch.where(is_reviewed, grid - num_classes, grid), is_reviewed


def blend_reviewed_templates(
    templates: torch.Tensor,
    features: torch.Tensor,
    reviewed: torch.Tensor,
    num_classes: int,
    prior: float,
) -> torch.Tensor:
    """Move each class template towards the mean of that class's reviewed cells.

    An image-level template of a seagrass class averages every cell of its images,
    background cells included; reviewed cells are pure examples. The weight of the
    reviewed mean is n / (n + prior) for n reviewed cells of the class, so a handful
    of reviews nudges a template and many of them define it.
    """
    reviewed_templates, present = class_templates(features, reviewed, num_classes)
    counts = torch.bincount(reviewed[reviewed >= 0], minlength=num_classes).float()
    share = (counts / (counts + prior)).to(templates.device)[:, None]
    blended = F.normalize((1 - share) * templates + share * reviewed_templates, dim=1)
    return torch.where(present[:, None].to(templates.device), blended, templates)


def pseudo_label_stats(
    pseudo: torch.Tensor, image_labels: torch.Tensor, reviewed: torch.Tensor, classes: list[str]
) -> dict[str, Any]:
    """How the pseudo-labels of seagrass images split; which classes got no cells."""
    seagrass = (image_labels > 0)[:, None, None].expand_as(pseudo) & (reviewed < 0)
    guessed = pseudo[seagrass]
    share = float((guessed == 0).float().mean()) if guessed.numel() else 0.0
    counts = torch.bincount(pseudo.reshape(-1), minlength=len(classes))
    present = set(image_labels.tolist())
    lost = [classes[c] for c in range(1, len(classes)) if c in present and counts[c] == 0]
    return {
        "seagrass_cells_to_background": round(share, 4),
        "cells_per_class": {classes[c]: int(counts[c]) for c in range(len(classes))},
        "classes_lost": lost,
    }


def _initial_model(
    init: str | Path, classes: list[str], resume_from: str | Path | None, backbone: str
) -> tuple[PatchClassifier, dict[str, Any]]:
    """The starting model for ``init`` / ``resume_from`` and a record of where it came from."""
    if resume_from is not None:
        bundle = load_bundle(resume_from, expected_classes=classes)
        return bundle.model, {
            "resume_from": str(resume_from),
            "resume_from_kind": bundle.meta.kind,
            "backbone": bundle.meta.backbone,
        }
    return initial_model(init, classes, backbone)


def _validation_set(
    val_images: str | Path,
    val_labels: str | Path,
    classes: list[str],
    rows: int,
    cols: int,
    patch_size: int | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    root = Path(val_images)
    if not root.is_dir():
        raise TrainingError(f"validation folder not found: {root}")
    paths = find_images(root)
    if not paths:
        raise TrainingError(f"no images found under {root}")
    truth, _ = load_cell_grid(val_labels, paths, root, classes, rows, cols)
    keep = (truth >= 0).flatten(1).any(dim=1)
    if not bool(keep.any()):
        raise TrainingError(f"{val_labels} labels no cell of the images under {root}")
    kept = [path for path, k in zip(paths, keep.tolist(), strict=True) if k]
    images = torch.stack([load_whole_image(p, rows, cols, patch_size) for p in kept])
    return images, truth[keep]


def score_cells(predicted: torch.Tensor, truth: torch.Tensor, classes: list[str]) -> dict[str, Any]:
    """Validation scores over the labelled cells (truth >= 0)."""
    mask = truth >= 0
    report = classification_report(truth[mask].numpy(), predicted[mask].numpy(), classes)
    return {
        "val_f1": report.f1,
        "val_presence_f1": report.presence_f1,
        "val_macro_f1": report.macro_f1,
        "val_per_class_f1": {s.name: s.f1 for s in report.per_class},
    }


def train_seafeats(
    data_dir: str | Path,
    *,
    out: str | Path,
    config: SeaFeatsConfig | None = None,
    cell_labels: str | Path | None = None,
    resume: bool = False,
    validation: Validation | None = None,
    device: str | None = None,
    progress: ProgressCallback | None = None,
    num_threads: int | None = None,
    pseudo_label_hook: Callable[[int, torch.Tensor, list[str]], None] | None = None,
    **options: Any,
) -> ModelBundle:
    """Train SeaFeats on ``DIR/<Class>/`` images and save the bundle to ``out``.

    ``config`` (:class:`SeaFeatsConfig`, the library's recipe by default) holds what the
    run learns with; keyword ``options`` named like its fields override it. ``cell_labels``
    is a reviewed cells CSV (those cells keep their label). ``config.resume_from``
    fine-tunes a trained bundle with strong augmentation. ``resume`` continues an
    interrupted run from ``out.ckpt``. ``validation`` (an images folder and the cells
    CSV that labels it) scores each epoch.
    ``pseudo_label_hook(epoch, labels (N, rows, cols), image keys)`` sees each epoch's
    pseudo-labels (benchmarks score them against the truth). Returns the trained bundle
    (kind seafeats, whole-image path).
    """
    config = with_overrides(SeaFeatsConfig, config, options)
    val_files = validation_files(validation)
    rows, cols, patch_size = config.rows, config.cols, config.patch_size
    threshold, batch_size, epochs = config.threshold, config.batch_size, config.epochs
    augment = config.augmentation()
    out = Path(out)
    run_device = resolve_device(device)
    reporter = Reporter(progress, "seafeats")
    with torch_threads(num_threads):
        seed_everything(config.seed)
        class_list, data, warnings = load_labelled_images(
            data_dir,
            classes=list(config.classes) if config.classes is not None else None,
            rows=rows,
            cols=cols,
            patch_size=patch_size,
            cell_labels=cell_labels,
            reporter=reporter,
        )
        num_classes = len(class_list)
        weights = parse_class_weights(config.class_weights, class_list)
        if not bool((data.labels > 0).any()):
            warnings.append("no seagrass images: every cell is background")
        val = (
            _validation_set(*val_files, class_list, rows, cols, patch_size)
            if val_files is not None
            else None
        )
        model, init_record = _initial_model(
            config.init, class_list, config.resume_from, config.backbone
        )
        place_model(model, run_device)
        # The feature-similarity labels come from the encoder being trained: fine-tuning
        # it fast (lr far above the paper's 1e-5) lets it drift until every cell looks
        # like its image's class. A separate, lower encoder rate keeps the features'
        # structure while the head learns quickly.
        encoder_rate = (
            min(config.lr, ENCODER_LR_CAP) if config.encoder_lr is None else config.encoder_lr
        )
        optimizer = torch.optim.Adam(
            [
                {"params": model.encoder.parameters(), "lr": encoder_rate},
                {"params": model.head.parameters(), "lr": config.lr},
            ]
        )
        scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
            optimizer, mode="max" if val is not None else "min", factor=0.5, patience=5
        )
        record: dict[str, Any] = {
            "trainer": "seafeats",
            **config.record(),
            "classes": class_list,
            "class_weights": weights,
            "augment": augment,
            "cell_labels": str(cell_labels) if cell_labels is not None else None,
            **init_record,
        }
        state = TrainState(model=model, optimizer=optimizer, scheduler=scheduler, config=record)
        scaler = grad_scaler(run_device)
        weight_tensor = torch.tensor(weights, dtype=torch.float32, device=run_device)
        n_images = data.images.shape[0]
        steps = max(1, -(-n_images // batch_size))
        collapse_reported = False

        def run_epoch(epoch: int) -> dict[str, Any]:
            nonlocal collapse_reported
            reporter(
                epoch=epoch,
                epochs=epochs,
                step=0,
                steps=steps,
                stage="templates",
                message="computing class templates",
            )
            features = extract_cell_features(
                model, data.images, rows, cols, run_device, mode=config.label_features
            )
            pseudo, templates = pseudo_label_cells(
                features,
                data.labels,
                data.reviewed,
                num_classes,
                threshold,
                review_prior=config.review_prior,
                refine_rounds=config.refine_rounds,
            )
            stats = pseudo_label_stats(pseudo, data.labels, data.reviewed, class_list)
            if pseudo_label_hook is not None:
                pseudo_label_hook(epoch, pseudo, data.keys)
            epoch_record: dict[str, Any] = {"pseudo_labels": stats}
            share = stats["seagrass_cells_to_background"]
            if share >= COLLAPSE_SHARE and bool((data.labels > 0).any()):
                epoch_record["collapsed"] = True
                if not collapse_reported:
                    message = COLLAPSE_EXPLANATION.format(
                        share=share,
                        epoch=epoch + 1,
                        threshold=f"threshold {threshold}"
                        if threshold is not None
                        else "template comparison",
                    )
                    warnings.append(message)
                    reporter(
                        epoch=epoch,
                        epochs=epochs,
                        step=0,
                        steps=steps,
                        message=f"warning: {message}",
                    )
                    collapse_reported = True
            template_device = templates.to(run_device)
            model.train()
            order = torch.randperm(n_images)
            total, count = 0.0, 0
            for step in range(steps):
                index = order[step * batch_size : (step + 1) * batch_size]
                batch = data.images[index].to(run_device).float() / 255.0
                # Online labels come from the batch's own (train-mode) features; by
                # default the epoch's labels from the template pass are used, which
                # compares like with like (eval-mode features against eval templates).
                grid = data.reviewed[index] if config.online_labels else pseudo[index]
                grid = mark_reviewed(grid, data.reviewed[index], num_classes).to(run_device)
                if augment == "strong":
                    batch, grid = strong_whole_image(batch, grid)
                elif augment == "flip":
                    batch, grid = flip_grid(batch, grid)
                grid, is_reviewed = split_marked(grid, num_classes)
                with autocast(run_device):
                    cell_features = model.grid_features(normalize(batch), rows, cols)
                    logits = model.head(cell_features)
                if config.online_labels:
                    targets, _ = pseudo_label_cells(
                        cell_features.detach().float(),
                        data.labels[index].to(run_device),
                        grid,
                        num_classes,
                        threshold,
                        templates=template_device,
                    )
                else:
                    targets = grid
                cell_weight = 1.0 + (config.reviewed_weight - 1.0) * is_reviewed.reshape(-1).float()
                loss = weighted_cross_entropy(
                    logits.float().reshape(-1, num_classes),
                    targets.reshape(-1),
                    weight_tensor,
                    cell_weight,
                )
                optimizer_step(optimizer, scaler, loss)
                total += loss.item() * index.numel()
                count += index.numel()
                reporter(epoch=epoch, epochs=epochs, step=step + 1, steps=steps, loss=loss.item())
            epoch_record["loss"] = total / count
            epoch_record["lr"] = optimizer.param_groups[1]["lr"]
            epoch_record["encoder_lr"] = optimizer.param_groups[0]["lr"]
            if val is not None:
                predicted = predict_cells(model, val[0], rows, cols, run_device)
                epoch_record.update(score_cells(predicted, val[1], class_list))
                scheduler.step(epoch_record["val_f1"])
            else:
                scheduler.step(epoch_record["loss"])
            return epoch_record

        run_epochs(
            state,
            epochs=epochs,
            run_epoch=run_epoch,
            checkpoint=checkpoint_path_for(out),
            resume=resume,
            reporter=reporter,
        )
        history_collapsed = any(h.get("collapsed") for h in state.history)
        if history_collapsed and not collapse_reported:
            # A resumed run whose collapse was seen before the interruption.
            warnings.append(
                COLLAPSE_EXPLANATION.format(
                    share=COLLAPSE_SHARE,
                    epoch="(earlier)",
                    threshold=f"threshold {threshold}"
                    if threshold is not None
                    else "template comparison",
                )
            )
        files = list(data.paths)
        if cell_labels is not None:
            files.append(Path(cell_labels))
        provenance = build_provenance(
            trainer="seafeats",
            hyperparameters=record,
            files=files,
            root=data_dir,
            state=state,
            device=run_device,
            warnings=warnings,
            extra={
                "images": n_images,
                "images_per_class": {
                    name: int((data.labels == i).sum()) for i, name in enumerate(class_list)
                },
                "reviewed_cells": int((data.reviewed >= 0).sum()),
                "collapsed": history_collapsed,
            },
        )
    model.cpu().eval()
    bundle = new_bundle(
        "seafeats",
        class_list,
        rows=rows,
        cols=cols,
        patch_size=patch_size,
        inference_path="whole",
        provenance=provenance,
        backbone=model.backbone,
    )
    bundle.model = model
    last = state.history[-1] if state.history else {}
    bundle.meta.metrics = {k: v for k, v in last.items() if k.startswith("val_")}
    save_bundle(bundle, out)
    checkpoint_path_for(out).unlink(missing_ok=True)
    return bundle
