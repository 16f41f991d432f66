"""Losses of the paper: NT-Xent (SimCLR pretext) and SeaFeats' template pseudo-labels.

SeaFeats' feature-similarity loss is a class-weighted cross-entropy between the
classifier's per-cell softmax and pseudo-labels that come from comparing each cell's
L2-normalised encoder feature with per-class templates (:func:`class_templates`,
:func:`template_pseudo_labels`).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

BACKGROUND = 0


def nt_xent(z1: torch.Tensor, z2: torch.Tensor, temperature: float = 0.07) -> torch.Tensor:
    """Normalised-temperature cross-entropy over the 2B views of a batch (SimCLR).

    ``z1[i]`` and ``z2[i]`` are two views of sample ``i``; each of the 2B views must
    pick its partner out of the other 2B - 1 views. Returns the mean over all 2B.
    """
    if z1.shape != z2.shape or z1.dim() != 2:
        raise ValueError(f"views must both be (B, D), got {tuple(z1.shape)} and {tuple(z2.shape)}")
    if temperature <= 0:
        raise ValueError(f"temperature must be positive, got {temperature}")
    batch = z1.shape[0]
    z = F.normalize(torch.cat([z1, z2]).float(), dim=1)
    logits = z @ z.T / temperature
    # A view is never its own candidate.
    logits.fill_diagonal_(float("-inf"))
    index = torch.arange(batch, device=z.device)
    targets = torch.cat([index + batch, index])
    return F.cross_entropy(logits, targets)


def class_templates(
    features: torch.Tensor, classes: torch.Tensor, num_classes: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean L2-normalised feature per class, re-normalised: ((C, D), present (C,) bool).

    ``features`` (N, D) are cell features and ``classes`` (N,) the class each cell
    counts for (its image-level label, or its reviewed label); cells with class < 0
    are left out. Absent classes get a zero template (cosine 0 with everything).
    """
    features = F.normalize(features.float(), dim=1)
    dim = features.shape[1]
    keep = classes >= 0
    sums = torch.zeros(num_classes, dim, dtype=features.dtype, device=features.device)
    sums.index_add_(0, classes[keep], features[keep])
    counts = torch.bincount(classes[keep], minlength=num_classes)
    present = counts > 0
    templates = F.normalize(sums, dim=1) * present[:, None]
    return templates, present


def template_pseudo_labels(
    features: torch.Tensor,
    image_labels: torch.Tensor,
    templates: torch.Tensor,
    threshold: float | None = None,
    tag_rule: str = "every",
) -> torch.Tensor:
    """SeaFeats pseudo-labels for cells (N, D) of images labelled ``image_labels`` (N,).

    A cell of an image of class c > 0 is background when it is more similar to the
    background template than to c's template, or (when ``threshold`` is set, as in the
    reference code) when its similarity to background exceeds ``threshold``; otherwise
    it is c. Cells of background images are background.

    ``tag_rule`` "present" reads an image's label as "c is present" rather than "every
    seagrass cell is c": a cell of a seagrass image takes whichever seagrass class's
    template it is most similar to (a second morphotype inside the meadow).
    """
    features = F.normalize(features.float(), dim=1)
    templates = F.normalize(templates.float(), dim=1)
    similarity = features @ templates.T  # (N, C) cosines
    to_background = similarity[:, BACKGROUND]
    own = image_labels.long().clamp(min=0)
    if tag_rule == "present":
        seagrass = similarity.clone()
        seagrass[:, BACKGROUND] = float("-inf")
        own = seagrass.argmax(dim=1)
    to_own = similarity.gather(1, own[:, None]).squeeze(1)
    is_background = to_background > to_own
    if threshold is not None:
        is_background |= to_background > threshold
    labels = torch.where(is_background, torch.zeros_like(image_labels), own)
    return labels.where(image_labels != BACKGROUND, torch.zeros_like(image_labels)).long()


def refine_pseudo_labels(
    features: torch.Tensor,
    image_labels: torch.Tensor,
    templates: torch.Tensor,
    *,
    rounds: int,
    threshold: float | None = None,
    fixed: torch.Tensor | None = None,
    tag_rule: str = "every",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pseudo-labels (N,) from ``templates`` (C, D), then sharpened: each template is
    rebuilt from the cells that carry its label and the cells relabelled, until no
    cell changes (at most ``rounds`` times; 0 is :func:`template_pseudo_labels`).
    Returns the labels and the templates that gave them.

    An image-level template of a seagrass class averages every cell of its images,
    background cells included, which pulls it towards background; a template of the
    cells labelled with the class is purer, and each round moves the boundary cells
    that the impure one misplaced (two-means within each image class, with one shared
    background). ``fixed`` (N,) holds labels that never change (reviewed cells; -1
    elsewhere). A class left with no cells keeps its previous template.
    """
    if fixed is None:
        fixed = torch.full_like(image_labels, -1)

    def assign(current: torch.Tensor) -> torch.Tensor:
        labels = template_pseudo_labels(features, image_labels, current, threshold, tag_rule)
        return torch.where(fixed >= 0, fixed, labels)

    labels = assign(templates)
    for _ in range(rounds):
        rebuilt, present = class_templates(features, labels, templates.shape[0])
        templates = torch.where(present[:, None].to(templates.device), rebuilt, templates)
        relabelled = assign(templates)
        if torch.equal(relabelled, labels):
            break
        labels = relabelled
    return labels, templates


def weighted_cross_entropy(
    logits: torch.Tensor,
    targets: torch.Tensor,
    class_weight: torch.Tensor,
    sample_weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """Class-weighted cross-entropy (M, C) x (M,) where some samples count more.

    ``sample_weight`` (M,) lets reviewed cells outweigh pseudo-labelled ones; with None
    or all ones it equals ``F.cross_entropy(logits, targets, weight=class_weight)``.
    """
    per_sample = F.cross_entropy(logits, targets, weight=class_weight, reduction="none")
    if sample_weight is None:
        sample_weight = torch.ones_like(per_sample)
    return (per_sample * sample_weight).sum() / (class_weight[targets] * sample_weight).sum()
