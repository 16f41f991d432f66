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

Here: loading the images, one epoch (:class:`SeaFeatsEpochs`) and saving the bundle;
the pseudo-labelling itself is in :mod:`ml.training.seafeats_labels`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ml.augment import flip_grid, strong_whole_image, water_cast
from ml.bundle import ModelBundle, load_bundle, new_bundle, save_bundle
from ml.classes import parse_class_weights
from ml.datasets import scan_labelled_folder
from ml.errors import SeagrassError, TrainingError
from ml.imageio import find_images
from ml.labels import image_key, match_images, read_cell_labels
from ml.losses import weighted_cross_entropy
from ml.metrics import classification_report
from ml.models import PatchClassifier
from ml.patches import load_many, load_whole_image, normalize
from ml.training.checkpoint import checkpoint_path_for, run_epochs
from ml.training.config import SeaFeatsConfig, Validation, validation_files, with_overrides
from ml.training.features import training_feature_summary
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
from ml.training.seafeats_labels import (
    COLLAPSE_SHARE,
    collapse_warning,
    extract_cell_features,
    mark_reviewed,
    pseudo_label_cells,
    pseudo_label_stats,
    split_marked,
)
from ml.training.state import TrainState

# By default the encoder never fine-tunes faster than this (the paper uses 1e-5 for
# everything over 150 epochs; the weak-supervision bench, at CPU scale and 15 epochs,
# keeps 94-98 % pseudo-label accuracy at 1e-4 while 1e-3 drifts to the naive labels).
ENCODER_LR_CAP = 1e-4
# Sees each epoch's pseudo-labels: (epoch, labels (N, rows, cols), image keys).
PseudoLabelHook = Callable[[int, torch.Tensor, list[str]], None]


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


@dataclass
class SeaFeatsEpochs:
    """One SeaFeats run's data, model and optimiser, and how each of its epochs goes:
    pseudo-label every cell from the class templates, train on the batches, validate and
    step the scheduler. ``run_epoch`` is what :func:`run_epochs` calls."""

    config: SeaFeatsConfig
    classes: list[str]
    class_weights: list[float]
    data: LabelledImages
    val: tuple[torch.Tensor, torch.Tensor] | None
    model: PatchClassifier
    state: TrainState
    device: torch.device
    reporter: Reporter
    warnings: list[str]
    pseudo_label_hook: PseudoLabelHook | None = None
    collapse_reported: bool = False

    def __post_init__(self) -> None:
        self.augment = self.config.augmentation()
        self.class_weight = torch.tensor(
            self.class_weights, dtype=torch.float32, device=self.device
        )
        self.scaler = grad_scaler(self.device)
        self.steps = max(1, -(-self.data.images.shape[0] // self.config.batch_size))

    def run_epoch(self, epoch: int) -> dict[str, Any]:
        """Label, train and validate once; the epoch's record for the history."""
        pseudo, templates, epoch_record = self.label_cells(epoch)
        epoch_record["loss"] = self.train_batches(epoch, pseudo, templates.to(self.device))
        optimizer = self.state.optimizer
        epoch_record["lr"] = optimizer.param_groups[1]["lr"]
        epoch_record["encoder_lr"] = optimizer.param_groups[0]["lr"]
        if self.val is not None:
            rows, cols = self.config.rows, self.config.cols
            predicted = predict_cells(self.model, self.val[0], rows, cols, self.device)
            epoch_record.update(score_cells(predicted, self.val[1], self.classes))
            self.state.scheduler.step(epoch_record["val_f1"])
        else:
            self.state.scheduler.step(epoch_record["loss"])
        return epoch_record

    def label_cells(self, epoch: int) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
        """This epoch's pseudo-labels and templates, and the record of how they split."""
        config, data = self.config, self.data
        self._report(epoch, 0, stage="templates", message="computing class templates")
        features = extract_cell_features(
            self.model,
            data.images,
            config.rows,
            config.cols,
            self.device,
            mode=config.label_features,
        )
        pseudo, templates = pseudo_label_cells(
            features,
            data.labels,
            data.reviewed,
            len(self.classes),
            config.threshold,
            review_prior=config.review_prior,
            refine_rounds=config.refine_rounds,
            tag_rule=config.tag_rule,
        )
        stats = pseudo_label_stats(pseudo, data.labels, data.reviewed, self.classes)
        if self.pseudo_label_hook is not None:
            self.pseudo_label_hook(epoch, pseudo, data.keys)
        epoch_record: dict[str, Any] = {"pseudo_labels": stats}
        share = stats["seagrass_cells_to_background"]
        if share >= COLLAPSE_SHARE and bool((data.labels > 0).any()):
            epoch_record["collapsed"] = True
            if not self.collapse_reported:
                message = collapse_warning(share, epoch + 1, config.threshold)
                self.warnings.append(message)
                self._report(epoch, 0, message=f"warning: {message}")
                self.collapse_reported = True
        return pseudo, templates, epoch_record

    def train_batches(self, epoch: int, pseudo: torch.Tensor, templates: torch.Tensor) -> float:
        """One pass over the training images in random batches; the mean loss per image."""
        self.model.train()
        if self.config.freeze_encoder:
            self.model.encoder.eval()  # a frozen encoder keeps its batch-norm statistics
        batch_size = self.config.batch_size
        order = torch.randperm(self.data.images.shape[0])
        total, count = 0.0, 0
        for step in range(self.steps):
            index = order[step * batch_size : (step + 1) * batch_size]
            loss = self.batch_loss(index, pseudo, templates)
            optimizer_step(self.state.optimizer, self.scaler, loss)
            total += loss.item() * index.numel()
            count += index.numel()
            self._report(epoch, step + 1, loss=loss.item())
        return total / count

    def batch_loss(
        self, index: torch.Tensor, pseudo: torch.Tensor, templates: torch.Tensor
    ) -> torch.Tensor:
        """The weighted cross-entropy of the images at ``index`` against their cell labels."""
        config, data, device = self.config, self.data, self.device
        num_classes = len(self.classes)
        batch = data.images[index].to(device).float() / 255.0
        # Online labels come from the batch's own (train-mode) features; by default the
        # epoch's labels from the template pass are used, which compares like with like
        # (eval-mode features against eval templates).
        grid = data.reviewed[index] if config.online_labels else pseudo[index]
        grid = mark_reviewed(grid, data.reviewed[index], num_classes).to(device)
        if self.augment == "strong":
            batch, grid = strong_whole_image(batch, grid)
        elif self.augment == "cast":
            batch, grid = water_cast(batch, grid)
        elif self.augment == "flip":
            batch, grid = flip_grid(batch, grid)
        grid, is_reviewed = split_marked(grid, num_classes)
        with autocast(device):
            cell_features = self.model.grid_features(normalize(batch), config.rows, config.cols)
            logits = self.model.head(cell_features)
        if config.online_labels:
            targets, _ = pseudo_label_cells(
                cell_features.detach().float(),
                data.labels[index].to(device),
                grid,
                num_classes,
                config.threshold,
                templates=templates,
                tag_rule=config.tag_rule,
            )
        else:
            targets = grid
        cell_weight = 1.0 + (config.reviewed_weight - 1.0) * is_reviewed.reshape(-1).float()
        return weighted_cross_entropy(
            logits.float().reshape(-1, num_classes),
            targets.reshape(-1),
            self.class_weight,
            cell_weight,
        )

    def _report(self, epoch: int, step: int, **fields: Any) -> None:
        self.reporter(epoch=epoch, epochs=self.config.epochs, step=step, steps=self.steps, **fields)


def _start_run(
    data_dir: str | Path,
    config: SeaFeatsConfig,
    cell_labels: str | Path | None,
    val_files: tuple[Path, Path] | None,
    device: torch.device,
    reporter: Reporter,
    pseudo_label_hook: PseudoLabelHook | None,
) -> SeaFeatsEpochs:
    """Load the images (and validation set), build the model, optimiser and run record."""
    rows, cols, patch_size = config.rows, config.cols, config.patch_size
    class_list, data, warnings = load_labelled_images(
        data_dir,
        classes=list(config.classes) if config.classes is not None else None,
        rows=rows,
        cols=cols,
        patch_size=patch_size,
        cell_labels=cell_labels,
        reporter=reporter,
    )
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
    place_model(model, device)
    if config.freeze_encoder:
        # No gradient reaches the encoder, so its backward pass is skipped too.
        model.encoder.requires_grad_(False)
    # The feature-similarity labels come from the encoder being trained: fine-tuning it
    # fast (lr far above the paper's 1e-5) lets it drift until every cell looks like its
    # image's class. A separate, lower encoder rate keeps the features' structure while
    # the head learns quickly.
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
        "augment": config.augmentation(),
        "cell_labels": str(cell_labels) if cell_labels is not None else None,
        **init_record,
    }
    state = TrainState(model=model, optimizer=optimizer, scheduler=scheduler, config=record)
    return SeaFeatsEpochs(
        config=config,
        classes=class_list,
        class_weights=weights,
        data=data,
        val=val,
        model=model,
        state=state,
        device=device,
        reporter=reporter,
        warnings=warnings,
        pseudo_label_hook=pseudo_label_hook,
    )


def _provenance(
    run: SeaFeatsEpochs, data_dir: str | Path, cell_labels: str | Path | None
) -> dict[str, Any]:
    """What the finished run learned from and how it went (collapse included)."""
    data, state = run.data, run.state
    history_collapsed = any(h.get("collapsed") for h in state.history)
    if history_collapsed and not run.collapse_reported:
        # A resumed run whose collapse was seen before the interruption.
        run.warnings.append(collapse_warning(COLLAPSE_SHARE, "(earlier)", run.config.threshold))
    files = list(data.paths)
    if cell_labels is not None:
        files.append(Path(cell_labels))
    return build_provenance(
        trainer="seafeats",
        hyperparameters=state.config,
        files=files,
        root=data_dir,
        state=state,
        device=run.device,
        warnings=run.warnings,
        extra={
            "images": data.images.shape[0],
            "images_per_class": {
                name: int((data.labels == i).sum()) for i, name in enumerate(run.classes)
            },
            "reviewed_cells": int((data.reviewed >= 0).sum()),
            "collapsed": history_collapsed,
        },
    )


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
    pseudo_label_hook: PseudoLabelHook | None = None,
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
    out = Path(out)
    run_device = resolve_device(device)
    reporter = Reporter(progress, "seafeats")
    with torch_threads(num_threads):
        seed_everything(config.seed)
        run = _start_run(
            data_dir, config, cell_labels, val_files, run_device, reporter, pseudo_label_hook
        )
        run_epochs(
            run.state,
            epochs=config.epochs,
            run_epoch=run.run_epoch,
            checkpoint=checkpoint_path_for(out),
            resume=resume,
            reporter=reporter,
        )
        provenance = _provenance(run, data_dir, cell_labels)
    model = run.model.cpu().eval()
    bundle = new_bundle(
        "seafeats",
        run.classes,
        rows=config.rows,
        cols=config.cols,
        patch_size=config.patch_size,
        inference_path="whole",
        provenance=provenance,
        backbone=model.backbone,
    )
    bundle.model = model
    last = run.state.history[-1] if run.state.history else {}
    bundle.meta.metrics = {k: v for k, v in last.items() if k.startswith("val_")}
    with torch_threads(num_threads):
        bundle.meta.features = training_feature_summary(bundle, run.data.paths, run_device)
    save_bundle(bundle, out)
    checkpoint_path_for(out).unlink(missing_ok=True)
    return bundle
