"""How SeaFeats pseudo-labels cells: class templates of encoder features, then each cell
goes to the nearer template (background or its image's class).

Before every epoch the L2-normalised cell features of all training images are averaged
per image-level class into templates (background included); a cell of an image labelled
c is pseudo-labelled background when it is closer to the background template than to
c's (and, optionally, when its similarity to background exceeds ``threshold``), else c.
Reviewed cells keep their reviewed label. :func:`collapse_warning` explains the run that
marked (nearly) every cell of its seagrass images background.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F

from ml.losses import class_templates, refine_pseudo_labels
from ml.models import PatchClassifier
from ml.patches import normalize
from ml.training.runtime import autocast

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


def pseudo_label_cells(
    features: torch.Tensor,
    image_labels: torch.Tensor,
    reviewed: torch.Tensor,
    num_classes: int,
    threshold: float | None,
    templates: torch.Tensor | None = None,
    review_prior: float | None = None,
    refine_rounds: int = 0,
    tag_rule: str = "every",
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
        tag_rule=tag_rule,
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


def collapse_warning(share: float, epoch: int | str, threshold: float | None) -> str:
    """The explanation of a collapsed run at ``epoch`` (1-based, or a word for an earlier one)."""
    rule = f"threshold {threshold}" if threshold is not None else "template comparison"
    return COLLAPSE_EXPLANATION.format(share=share, epoch=epoch, threshold=rule)
