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
from pathlib import Path
from typing import Any

import torch

from ml.augment import random_flips, strong_whole_image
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
    rows, cols, patch_size = config.rows, config.cols, config.patch_size
    epochs, batch_size, reviewed_weight = config.epochs, config.batch_size, config.reviewed_weight
    augmentation = config.augmentation()
    resume_from = config.resume_from
    classes = config.classes
    out = Path(out)
    root = Path(data_dir)
    run_device = resolve_device(device)
    reporter = Reporter(progress, "seaclip")
    warnings: list[str] = []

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
    records = scan_images(root)
    weights = parse_class_weights(config.class_weights, class_list)

    pseudo, missing = _match_labels(
        read_cell_labels(pseudo_labels, class_list), records, root, rows, cols, str(pseudo_labels)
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
            read_cell_labels(cell_labels, class_list), records, root, rows, cols, str(cell_labels)
        )
        if missing_reviewed:
            warnings.append(
                f"{len(missing_reviewed)} image(s) in {cell_labels} are not under {root}"
            )
    labels, changed = combine_labels(pseudo, reviewed)

    record: dict[str, Any] = {
        "trainer": "seaclip",
        **config.record(),
        "classes": class_list,
        "class_weights": weights,
        "init": str(start_from),
        "fine_tune": resume_from is not None,
        "augment": augmentation,
        "pseudo_labels_sha256": file_sha256(pseudo_labels),
        "cell_labels_sha256": file_sha256(cell_labels) if cell_labels is not None else None,
    }
    with torch_threads(num_threads):
        seed_everything(config.seed)
        patches, targets = load_labelled_patches(labels, rows, cols, patch_size, reporter)
        patch_weight = 1.0 + (reviewed_weight - 1.0) * reviewed_mask(labels, reviewed).float()
        val: tuple[torch.Tensor, torch.Tensor] | None = None
        if val_files is not None:
            val_root, val_labels = val_files
            val_records = scan_images(val_root)
            val_cells, _ = _match_labels(
                read_cell_labels(val_labels, class_list),
                val_records,
                val_root,
                rows,
                cols,
                str(val_labels),
            )
            if not val_cells:
                raise TrainingError(f"none of the cells in {val_labels} match images in {val_root}")
            val = load_labelled_patches(val_cells, rows, cols, patch_size)
        model, init_info = initial_model(start_from, class_list, config.backbone)
        place_model(model, run_device)
        optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
        state = TrainState(model=model, optimizer=optimizer, config=record)
        scaler = grad_scaler(run_device)
        class_weight = torch.tensor(weights, dtype=torch.float32, device=run_device)
        count = patches.shape[0]
        steps = max(1, -(-count // batch_size))

        def run_epoch(epoch: int) -> dict[str, Any]:
            model.train()
            order = torch.randperm(count)
            total = 0.0
            correct = 0
            for step in range(steps):
                index = order[step * batch_size : (step + 1) * batch_size]
                batch = patches[index].to(run_device).float() / 255.0
                target = targets[index].to(run_device)
                if augmentation == "flip":
                    batch = random_flips(batch)
                elif augmentation == "strong":
                    batch, _ = strong_whole_image(batch, target[:, None, None])
                with autocast(run_device):
                    logits = model(normalize(batch))
                loss = weighted_cross_entropy(
                    logits.float(), target, class_weight, patch_weight[index].to(run_device)
                )
                optimizer_step(optimizer, scaler, loss)
                total += loss.item() * index.numel()
                correct += int((logits.argmax(dim=1) == target).sum())
                reporter(epoch=epoch, epochs=epochs, step=step + 1, steps=steps, loss=loss.item())
            record: dict[str, Any] = {"loss": total / count, "train_accuracy": correct / count}
            if val is not None:
                record.update(_evaluate(model, *val, class_list, run_device, max(batch_size, 64)))
            return record

        checkpoint = checkpoint_path_for(out)
        started = time.perf_counter()
        run_epochs(
            state,
            epochs=epochs,
            run_epoch=run_epoch,
            checkpoint=checkpoint,
            resume=resume,
            reporter=reporter,
        )
        label_counts = Counter(class_list[int(t)] for t in targets)
        provenance = build_provenance(
            trainer="seaclip",
            hyperparameters=record,
            files=sorted(labels),
            root=root,
            state=state,
            device=run_device,
            warnings=warnings,
            extra={
                **init_info,
                "pseudo_labels": {"path": str(pseudo_labels), "images": len(pseudo)},
                "cell_labels": (
                    {
                        "path": str(cell_labels),
                        "cells": sum(len(c) for c in reviewed.values()),
                        "changed": changed,
                    }
                    if cell_labels is not None
                    else None
                ),
                "patches": count,
                "label_counts": dict(label_counts),
                "session_wall_s": time.perf_counter() - started,
            },
        )
    bundle = new_bundle(
        "seaclip",
        class_list,
        rows=rows,
        cols=cols,
        patch_size=patch_size,
        inference_path="patch",
        provenance=provenance,
        backbone=model.backbone,
    )
    bundle.model.load_state_dict({k: v.detach().cpu() for k, v in model.state_dict().items()})
    bundle.model.eval()
    last = state.history[-1] if state.history else {}
    bundle.meta.metrics = {k: v for k, v in last.items() if k.startswith("val_")}
    save_bundle(bundle, out)
    checkpoint.unlink(missing_ok=True)
    return bundle
