"""SeaCLIP: a per-patch classifier trained on CLIP's cell pseudo-labels.

The pseudo-labels come from ``seagrass pseudo-label`` (``ml.clip.pseudo_label``), a
cells CSV ``image,row,col,label,...``. Reviewed cells (``cell_labels``) override the
pseudo-label of exactly those cells and may add cells that have none. Every labelled
cell is cropped from its photo, resized to ``patch_size`` and classified alone
(``PatchClassifier.forward``), which is the bundle's inference path ``patch``.

Loss: class-weighted cross-entropy; optimiser Adam; batches of 32 patches by default.
Augmentation: random flips (``augment`` "flip"), or with ``resume_from`` (fine-tuning a
trained bundle on a new survey) the strong colour/contrast/blur/scale/flip augmentation
of ``ml.augment``.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ml.augment import random_flips, strong_whole_image, water_cast
from ml.bundle import ModelBundle, file_sha256, load_bundle, new_bundle, save_bundle
from ml.classes import parse_class_weights
from ml.datasets import ImageRecord, scan_images, scan_labelled_folder
from ml.errors import TrainingError
from ml.labels import CellLabels, image_key, match_images, read_cell_labels
from ml.losses import weighted_cross_entropy
from ml.metrics import classification_report
from ml.models import PatchClassifier
from ml.patches import load_grid_patches, normalize
from ml.training.checkpoint import checkpoint_path_for, run_epochs
from ml.training.config import SeaClipConfig, Validation, validation_files, with_overrides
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
from ml.training.state import TrainState


def _match_labels(
    labels: CellLabels,
    records: Sequence[ImageRecord],
    root: Path,
    rows: int,
    cols: int,
    source: str,
) -> tuple[dict[Path, dict[tuple[int, int], int]], list[str]]:
    """Labels keyed by image path; cells outside the grid are an error; unmatched keys back."""
    paths = [record.path for record in records]
    matched, missing = match_images(list(labels), paths, root)
    by_path: dict[Path, dict[tuple[int, int], int]] = {}
    for key, path in matched.items():
        for row, col in labels[key]:
            if row >= rows or col >= cols:
                raise TrainingError(
                    f"{source}: cell row {row} col {col} of {key} lies outside the "
                    f"{rows} x {cols} grid"
                )
        by_path.setdefault(path, {}).update(labels[key])
    return by_path, missing


def combine_labels(
    pseudo: dict[Path, dict[tuple[int, int], int]],
    reviewed: dict[Path, dict[tuple[int, int], int]],
) -> tuple[dict[Path, dict[tuple[int, int], int]], int]:
    """Pseudo-labels with reviewed cells laid over them; also how many labels changed."""
    combined = {path: dict(cells) for path, cells in pseudo.items()}
    changed = 0
    for path, cells in reviewed.items():
        target = combined.setdefault(path, {})
        for cell, label in cells.items():
            if target.get(cell) != label:
                changed += 1
            target[cell] = label
    return combined, changed


def reviewed_mask(
    labels: dict[Path, dict[tuple[int, int], int]],
    reviewed: dict[Path, dict[tuple[int, int], int]],
) -> torch.Tensor:
    """(N,) bool in :func:`load_labelled_patches` order: which patches a person labelled."""
    return torch.tensor(
        [
            cell in reviewed.get(path, {})
            for path in sorted(labels)
            for cell in sorted(labels[path])
        ],
        dtype=torch.bool,
    )


def load_labelled_patches(
    labels: dict[Path, dict[tuple[int, int], int]],
    rows: int,
    cols: int,
    patch_size: int,
    reporter: Reporter | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every labelled cell cropped and resized: (N, 3, p, p) uint8 and (N,) class indices."""
    patches: list[torch.Tensor] = []
    targets: list[int] = []
    paths = sorted(labels)
    for done, path in enumerate(paths, start=1):
        cells = sorted(labels[path])
        grid = load_grid_patches(path, rows, cols, patch_size)
        index = torch.tensor([row * cols + col for row, col in cells], dtype=torch.long)
        patches.append(grid[index])
        targets.extend(labels[path][cell] for cell in cells)
        if reporter is not None:
            reporter(
                epoch=0,
                epochs=1,
                step=0,
                steps=1,
                stage="load",
                message=f"loaded {done}/{len(paths)}",
            )
    return torch.cat(patches), torch.tensor(targets, dtype=torch.long)


def _evaluate(
    model: PatchClassifier,
    patches: torch.Tensor,
    targets: torch.Tensor,
    classes: Sequence[str],
    device: torch.device,
    batch_size: int,
) -> dict[str, Any]:
    model.eval()
    predictions = []
    with torch.inference_mode():
        for start in range(0, patches.shape[0], batch_size):
            batch = normalize(patches[start : start + batch_size].to(device))
            with autocast(device):
                predictions.append(model(batch).float().argmax(dim=1).cpu())
    report = classification_report(targets.numpy(), torch.cat(predictions).numpy(), classes)
    return {
        "val_f1": report.f1,
        "val_macro_f1": report.macro_f1,
        "val_presence_f1": report.presence_overall_f1,
    }


@dataclass
class SeaClipLabels:
    """The cell labels a SeaCLIP run trains on, keyed by image path then (row, col)."""

    pseudo: dict[Path, dict[tuple[int, int], int]]
    reviewed: dict[Path, dict[tuple[int, int], int]]
    combined: dict[Path, dict[tuple[int, int], int]]
    changed: int  # pseudo-labels a reviewed cell replaced or added


def _resolve_classes(config: SeaClipConfig, root: Path) -> tuple[list[str], str | Path]:
    """The run's class list and the model it starts from (a fine-tuned bundle's own classes)."""
    resume_from, classes = config.resume_from, config.classes
    start_from = resume_from if resume_from is not None else config.init
    if resume_from is not None:
        base = load_bundle(resume_from)
        if classes is not None and list(classes) != base.meta.classes:
            raise TrainingError(
                f"{resume_from} was trained for classes {base.meta.classes}, not {list(classes)}"
            )
        classes = base.meta.classes
    # Only the cells CSV carries labels, so any layout works once the classes are known;
    # without them the class folders give the list (background first).
    class_list = list(classes) if classes is not None else scan_labelled_folder(root)[0]
    return class_list, start_from


def _read_labels(
    root: Path,
    records: Sequence[ImageRecord],
    classes: list[str],
    config: SeaClipConfig,
    pseudo_labels: str | Path,
    cell_labels: str | Path | None,
    warnings: list[str],
) -> SeaClipLabels:
    """The pseudo-labels with reviewed cells laid over them; what does not match warns."""
    rows, cols = config.rows, config.cols
    pseudo, missing = _match_labels(
        read_cell_labels(pseudo_labels, classes), records, root, rows, cols, str(pseudo_labels)
    )
    if not pseudo:
        raise TrainingError(
            f"none of the images in {pseudo_labels} are under {root} "
            "(pseudo-label the same folder you train on)"
        )
    if missing:
        warnings.append(f"{len(missing)} image(s) in {pseudo_labels} are not under {root}")
    unlabelled = [r.path for r in records if r.path not in pseudo]
    if unlabelled:
        warnings.append(
            f"{len(unlabelled)} image(s) have no pseudo-labels, "
            f"e.g. {image_key(unlabelled[0], root)}"
        )
    reviewed: dict[Path, dict[tuple[int, int], int]] = {}
    if cell_labels is not None:
        reviewed, missing_reviewed = _match_labels(
            read_cell_labels(cell_labels, classes), records, root, rows, cols, str(cell_labels)
        )
        if missing_reviewed:
            warnings.append(
                f"{len(missing_reviewed)} image(s) in {cell_labels} are not under {root}"
            )
    combined, changed = combine_labels(pseudo, reviewed)
    return SeaClipLabels(pseudo, reviewed, combined, changed)


def _validation_patches(
    val_files: tuple[Path, Path], classes: list[str], config: SeaClipConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """The labelled cells of the validation folder, cropped like the training cells."""
    val_root, val_labels = val_files
    val_cells, _ = _match_labels(
        read_cell_labels(val_labels, classes),
        scan_images(val_root),
        val_root,
        config.rows,
        config.cols,
        str(val_labels),
    )
    if not val_cells:
        raise TrainingError(f"none of the cells in {val_labels} match images in {val_root}")
    return load_labelled_patches(val_cells, config.rows, config.cols, config.patch_size)


@dataclass
class SeaClipEpochs:
    """One SeaCLIP run's patches, model and optimiser, and how each epoch goes: the
    patches in random batches, then validation. ``run_epoch`` is what
    :func:`run_epochs` calls."""

    config: SeaClipConfig
    classes: list[str]
    patches: torch.Tensor
    targets: torch.Tensor
    patch_weight: torch.Tensor
    class_weight: torch.Tensor
    val: tuple[torch.Tensor, torch.Tensor] | None
    model: PatchClassifier
    state: TrainState
    device: torch.device
    reporter: Reporter

    def __post_init__(self) -> None:
        self.augmentation = self.config.augmentation()
        self.scaler = grad_scaler(self.device)
        self.steps = max(1, -(-self.patches.shape[0] // self.config.batch_size))

    def run_epoch(self, epoch: int) -> dict[str, Any]:
        """Train on every patch once, then validate; the epoch's record for the history."""
        model, device, batch_size = self.model, self.device, self.config.batch_size
        model.train()
        count = self.patches.shape[0]
        order = torch.randperm(count)
        total = 0.0
        correct = 0
        for step in range(self.steps):
            index = order[step * batch_size : (step + 1) * batch_size]
            batch = self.patches[index].to(device).float() / 255.0
            target = self.targets[index].to(device)
            if self.augmentation == "flip":
                batch = random_flips(batch)
            elif self.augmentation == "strong":
                batch, _ = strong_whole_image(batch, target[:, None, None])
            elif self.augmentation == "cast":
                batch, _ = water_cast(batch, target[:, None, None])
            with autocast(device):
                logits = model(normalize(batch))
            loss = weighted_cross_entropy(
                logits.float(), target, self.class_weight, self.patch_weight[index].to(device)
            )
            optimizer_step(self.state.optimizer, self.scaler, loss)
            total += loss.item() * index.numel()
            correct += int((logits.argmax(dim=1) == target).sum())
            self.reporter(
                epoch=epoch,
                epochs=self.config.epochs,
                step=step + 1,
                steps=self.steps,
                loss=loss.item(),
            )
        record: dict[str, Any] = {"loss": total / count, "train_accuracy": correct / count}
        if self.val is not None:
            record.update(_evaluate(model, *self.val, self.classes, device, max(batch_size, 64)))
        return record


def _provenance(
    run: SeaClipEpochs,
    labels: SeaClipLabels,
    root: Path,
    paths: tuple[str | Path, str | Path | None],
    init_info: dict[str, Any],
    started: float,
    warnings: list[str],
) -> dict[str, Any]:
    """What the finished run learned from: images, label files and label counts."""
    pseudo_labels, cell_labels = paths
    label_counts = Counter(run.classes[int(t)] for t in run.targets)
    return build_provenance(
        trainer="seaclip",
        hyperparameters=run.state.config,
        files=sorted(labels.combined),
        root=root,
        state=run.state,
        device=run.device,
        warnings=warnings,
        extra={
            **init_info,
            "pseudo_labels": {"path": str(pseudo_labels), "images": len(labels.pseudo)},
            "cell_labels": (
                {
                    "path": str(cell_labels),
                    "cells": sum(len(c) for c in labels.reviewed.values()),
                    "changed": labels.changed,
                }
                if cell_labels is not None
                else None
            ),
            "patches": run.patches.shape[0],
            "label_counts": dict(label_counts),
            "session_wall_s": time.perf_counter() - started,
        },
    )


def train_seaclip(
    data_dir: str | Path,
    *,
    pseudo_labels: str | Path,
    out: str | Path,
    config: SeaClipConfig | None = None,
    cell_labels: str | Path | None = None,
    resume: bool = False,
    validation: Validation | None = None,
    device: str | None = None,
    progress: ProgressCallback | None = None,
    num_threads: int | None = None,
    **options: Any,
) -> ModelBundle:
    """Train SeaCLIP on the pseudo-labelled cells of ``data_dir``; save a bundle to ``out``.

    ``data_dir`` is the folder the pseudo-labels were made for: ``ROOT/<Class>/``
    (the folders fix the class list, background first) or any layout with
    ``config.classes``. ``config`` (:class:`SeaClipConfig`) holds what the run learns
    with; keyword ``options`` named like its fields override it. ``config.resume_from``
    fine-tunes a trained bundle (its weights and class list) with strong augmentation;
    ``resume`` continues an interrupted run from ``out``'s checkpoint (``out.ckpt``).
    ``cell_labels`` (reviewed cells) override the pseudo-labels of those cells.
    ``validation`` (an images folder and the cells CSV that labels it) scores each epoch.
    """
    config = with_overrides(SeaClipConfig, config, options)
    val_files = validation_files(validation)
    out = Path(out)
    root = Path(data_dir)
    run_device = resolve_device(device)
    reporter = Reporter(progress, "seaclip")
    warnings: list[str] = []
    class_list, start_from = _resolve_classes(config, root)
    records = scan_images(root)
    weights = parse_class_weights(config.class_weights, class_list)
    labels = _read_labels(root, records, class_list, config, pseudo_labels, cell_labels, warnings)
    record: dict[str, Any] = {
        "trainer": "seaclip",
        **config.record(),
        "classes": class_list,
        "class_weights": weights,
        "init": str(start_from),
        "fine_tune": config.resume_from is not None,
        "augment": config.augmentation(),
        "pseudo_labels_sha256": file_sha256(pseudo_labels),
        "cell_labels_sha256": file_sha256(cell_labels) if cell_labels is not None else None,
    }
    with torch_threads(num_threads):
        seed_everything(config.seed)
        patches, targets = load_labelled_patches(
            labels.combined, config.rows, config.cols, config.patch_size, reporter
        )
        reviewed = reviewed_mask(labels.combined, labels.reviewed).float()
        patch_weight = 1.0 + (config.reviewed_weight - 1.0) * reviewed
        val = _validation_patches(val_files, class_list, config) if val_files is not None else None
        model, init_info = initial_model(start_from, class_list, config.backbone)
        place_model(model, run_device)
        optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
        run = SeaClipEpochs(
            config=config,
            classes=class_list,
            patches=patches,
            targets=targets,
            patch_weight=patch_weight,
            class_weight=torch.tensor(weights, dtype=torch.float32, device=run_device),
            val=val,
            model=model,
            state=TrainState(model=model, optimizer=optimizer, config=record),
            device=run_device,
            reporter=reporter,
        )
        checkpoint = checkpoint_path_for(out)
        started = time.perf_counter()
        run_epochs(
            run.state,
            epochs=config.epochs,
            run_epoch=run.run_epoch,
            checkpoint=checkpoint,
            resume=resume,
            reporter=reporter,
        )
        provenance = _provenance(
            run, labels, root, (pseudo_labels, cell_labels), init_info, started, warnings
        )
    bundle = new_bundle(
        "seaclip",
        class_list,
        rows=config.rows,
        cols=config.cols,
        patch_size=config.patch_size,
        inference_path="patch",
        provenance=provenance,
        backbone=model.backbone,
    )
    bundle.model.load_state_dict({k: v.detach().cpu() for k, v in model.state_dict().items()})
    bundle.model.eval()
    last = run.state.history[-1] if run.state.history else {}
    bundle.meta.metrics = {k: v for k, v in last.items() if k.startswith("val_")}
    with torch_threads(num_threads):
        bundle.meta.features = training_feature_summary(bundle, sorted(labels.combined), run_device)
    save_bundle(bundle, out)
    checkpoint.unlink(missing_ok=True)
    return bundle
