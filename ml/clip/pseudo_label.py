"""Zero-shot CLIP pseudo-labels for every grid cell of every training image (SeaCLIP).

Each cell is cropped from the photo and passed through CLIP's own preprocess; the text
features of all prompts are encoded once. Softmax over *all* prompts (with CLIP's logit
scale) gives one probability per prompt; a group's probability is the sum over its
prompts. The cell's group is the group of the single most probable prompt (the paper's
rule), and its label follows from that group:

* a background group -> the background class (class 0);
* an outlier group (Fish) -> the class it maps to when the project has it, else background;
* a seagrass group -> the image's folder label, unless that label is background or an
  outlier class (an image tagged as such has no seagrass of a known kind) -> background.
  Images without labels (``image_labels=False``, the Global Wetlands case where CLIP is
  the only supervision) take the class named like the seagrass group instead.

The CSV written is ``image,row,col,label,prob_<group>...`` (see :mod:`ml.labels`).
"""

from __future__ import annotations

import hashlib
import os
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch

from ml.clip.loader import ClipModel
from ml.clip.prompts import PromptSet, default_prompts
from ml.datasets import ImageRecord, default_class_order, scan_images, scan_labelled_folder
from ml.device import autocast_dtype
from ml.errors import SeagrassError
from ml.grid import grid_cells, validate_grid
from ml.imageio import load_image
from ml.labels import CellLabel, image_key, write_cell_labels
from ml.training.progress import ProgressCallback, Reporter

STAGE = "pseudo-label"


@dataclass(frozen=True)
class CellPseudoLabel:
    """CLIP's verdict on one cell: the label, the winning group and every group's probability."""

    image: str
    row: int
    col: int
    label: str
    group: str
    probs: dict[str, float]


def group_probabilities(
    logits: torch.Tensor, owners: Sequence[int], num_groups: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-group probabilities (N, G) and the group of the top prompt (N,).

    ``logits`` are (N, P) scaled image-prompt similarities; ``owners[p]`` is the group
    index of prompt ``p``. Probabilities are a softmax over all prompts summed per group.
    """
    if logits.ndim != 2 or logits.shape[1] != len(owners):
        raise ValueError(f"logits of shape {tuple(logits.shape)} do not fit {len(owners)} prompts")
    owner = torch.as_tensor(list(owners), dtype=torch.long, device=logits.device)
    probs = logits.float().softmax(dim=1)
    grouped = torch.zeros(logits.shape[0], num_groups, dtype=probs.dtype, device=probs.device)
    grouped.index_add_(1, owner, probs)
    return grouped, owner[probs.argmax(dim=1)]


def decide_label(
    group: str, image_label: str | None, prompts: PromptSet, classes: Sequence[str]
) -> str:
    """The class of a cell whose top prompt is in ``group`` (rules in the module docstring)."""
    background = classes[0]
    if group in prompts.background_groups:
        return background
    if group in prompts.outliers:
        return prompts.outlier_class(group, classes) or background
    if image_label is None:
        if group not in classes:
            raise SeagrassError(
                f"seagrass prompt group {group!r} is not a class of {list(classes)}; "
                "without image labels every seagrass group must name a class"
            )
        return group
    outlier_classes = set(prompts.outliers.values())
    if image_label == background or image_label in outlier_classes:
        return background
    return image_label


def check_prompts_fit(prompts: PromptSet, classes: Sequence[str], image_labels: bool) -> None:
    """Raise before any work when the prompt groups cannot label cells of these classes."""
    if not image_labels:
        for group in prompts.seagrass_groups:
            decide_label(group, None, prompts, classes)


def _records_from(
    data: str | Path | Sequence[ImageRecord],
    classes: Sequence[str] | None,
    root: str | Path | None,
    image_labels: bool,
) -> tuple[list[str], list[ImageRecord], Path]:
    if not image_labels and classes is None:
        raise SeagrassError("pseudo-labelling without image labels needs the class list")
    if isinstance(data, str | Path):
        if not image_labels:
            return list(classes or []), scan_images(data), Path(data)
        found_classes, records = scan_labelled_folder(data, classes)
        return found_classes, records, Path(data)
    records = list(data)
    if not records:
        raise SeagrassError("no images to pseudo-label")
    if not image_labels:
        records = [ImageRecord(path=r.path, label=None) for r in records]
        base = (
            root if root is not None else os.path.commonpath([str(r.path.parent) for r in records])
        )
        return list(classes or []), records, Path(base)
    unlabelled = [str(r.path) for r in records if r.label is None]
    if unlabelled:
        raise SeagrassError(
            f"{unlabelled[0]} has no image label (pass image_labels=False to label "
            "cells by prompt group alone)"
        )
    names = [str(r.label) for r in records]
    found = list(classes) if classes is not None else default_class_order(sorted(set(names)))
    unknown = sorted(set(names) - set(found))
    if unknown:
        raise SeagrassError(f"image label(s) {', '.join(unknown)} are not classes {found}")
    if root is None:
        root = os.path.commonpath([str(r.path.parent.parent) for r in records])
    return found, records, Path(root)


def _clip_input_size(clip: ClipModel) -> int:
    size = getattr(getattr(clip.model, "visual", None), "image_size", 224)
    if isinstance(size, tuple | list):
        return int(max(size))
    return int(size)


def pseudo_label(
    data: str | Path | Sequence[ImageRecord],
    *,
    clip: ClipModel,
    prompts: PromptSet | None = None,
    rows: int = 5,
    cols: int = 8,
    classes: Sequence[str] | None = None,
    root: str | Path | None = None,
    batch_size: int = 64,
    image_labels: bool = True,
    mixed_precision: bool = True,
    progress: ProgressCallback | None = None,
) -> list[CellPseudoLabel]:
    """Label every cell of every image with zero-shot CLIP.

    ``data`` is a ``ROOT/<Class>/`` folder or a list of labelled records (whose keys
    are made relative to ``root``, by default their class folders' common parent).
    ``classes`` defaults to the folders' order (background first). ``prompts``
    defaults to the supplement's set, with the Fish group when the project has Fish.
    ``image_labels=False`` ignores folders (any layout): seagrass cells then take the
    class named like their prompt group, and ``classes`` must be given.
    """
    validate_grid(rows, cols)
    if batch_size < 1:
        raise SeagrassError(f"batch size must be at least 1, got {batch_size}")
    class_list, records, base = _records_from(data, classes, root, image_labels)
    if len(class_list) < 2:
        raise SeagrassError(f"need at least 2 classes (background first), got {class_list}")
    prompt_set = prompts if prompts is not None else default_prompts(class_list)
    check_prompts_fit(prompt_set, class_list, image_labels)
    groups = prompt_set.group_names
    texts, owners = prompt_set.flat()
    reporter = Reporter(progress, STAGE)
    dtype = autocast_dtype(clip.device) if mixed_precision else None

    def run(batch: list[torch.Tensor]) -> torch.Tensor:
        images = torch.stack(batch)
        if dtype is None:
            return clip.encode_images(images)
        with torch.autocast(device_type=clip.device.type, dtype=dtype):
            return clip.encode_images(images)

    text_features = clip.encode_text(texts)
    scale = clip.logit_scale
    side = _clip_input_size(clip)
    results: list[CellPseudoLabel] = []
    pending: list[tuple[str, str | None, int, int]] = []  # key, image label, row, col
    batch: list[torch.Tensor] = []

    def flush() -> None:
        if not batch:
            return
        features = run(batch)
        logits = scale * features @ text_features.T
        grouped, winners = group_probabilities(logits, owners, len(groups))
        for (key, label, row, col), probs, winner in zip(
            pending, grouped.tolist(), winners.tolist(), strict=True
        ):
            group = groups[winner]
            results.append(
                CellPseudoLabel(
                    image=key,
                    row=row,
                    col=col,
                    label=decide_label(group, label, prompt_set, class_list),
                    group=group,
                    probs={name: float(p) for name, p in zip(groups, probs, strict=True)},
                )
            )
        batch.clear()
        pending.clear()

    reporter(epoch=0, epochs=1, step=0, steps=len(records), message="encoding prompts done")
    with torch.inference_mode():
        for index, record in enumerate(records):
            loaded = load_image(record.path, reduce_to=(cols * side, rows * side))
            image = loaded.image
            key = image_key(record.path, base)
            for cell in grid_cells(image.width, image.height, rows, cols):
                batch.append(clip.preprocess(image.crop(cell.box())))
                pending.append((key, record.label, cell.row, cell.col))
                if len(batch) >= batch_size:
                    flush()
            reporter(epoch=0, epochs=1, step=index + 1, steps=len(records), message=key)
        flush()
    return results


def to_cell_labels(labels: Sequence[CellPseudoLabel], prompts: PromptSet) -> list[CellLabel]:
    """Rows for :func:`ml.labels.write_cell_labels`: label plus ``prob_<group>`` columns."""
    groups = prompts.group_names
    return [
        CellLabel(
            image=cell.image,
            row=cell.row,
            col=cell.col,
            label=cell.label,
            extra={f"prob_{name}": round(cell.probs[name], 6) for name in groups},
        )
        for cell in labels
    ]


def write_pseudo_labels(
    path: str | Path, labels: Sequence[CellPseudoLabel], prompts: PromptSet
) -> Path:
    """Write ``image,row,col,label,prob_<group>...`` atomically."""
    return write_cell_labels(path, to_cell_labels(labels, prompts))


def summarise(labels: Sequence[CellPseudoLabel]) -> dict[str, int]:
    """Cells per label, most common first."""
    return dict(Counter(cell.label for cell in labels).most_common())


def labelling_fingerprint(prompts: PromptSet, clip: ClipModel, rows: int, cols: int) -> str:
    """What one image's pseudo-labels depend on besides its pixels: reuse them when equal."""
    text = f"{prompts.fingerprint()}\n{clip.identity}\n{rows}x{cols}"
    return hashlib.sha256(text.encode("utf-8")).hexdigest()
