"""How reviewed cells count in training: loss weights that follow their cells through
augmentation, templates sharpened by reviews, and the SeaCLIP patch mask."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from ml.augment import flip_grid
from ml.errors import TrainingError
from ml.losses import weighted_cross_entropy
from ml.synthetic import make_survey
from ml.training.seaclip import load_labelled_patches, reviewed_mask
from ml.training.seafeats import train_seafeats
from ml.training.seafeats_labels import blend_reviewed_templates, mark_reviewed, split_marked


def test_weighted_cross_entropy_equals_torch_without_sample_weights() -> None:
    generator = torch.Generator().manual_seed(0)
    logits = torch.randn(12, 4, generator=generator)
    targets = torch.randint(0, 4, (12,), generator=generator)
    class_weight = torch.tensor([1.0, 1.5, 1.2, 1.2])
    expected = F.cross_entropy(logits, targets, weight=class_weight)
    assert torch.allclose(weighted_cross_entropy(logits, targets, class_weight), expected)
    ones = torch.ones(12)
    assert torch.allclose(weighted_cross_entropy(logits, targets, class_weight, ones), expected)


def test_a_sample_weight_of_k_counts_like_k_copies() -> None:
    generator = torch.Generator().manual_seed(1)
    logits = torch.randn(5, 3, generator=generator)
    targets = torch.tensor([0, 1, 2, 1, 0])
    class_weight = torch.tensor([1.0, 2.0, 0.5])
    weights = torch.tensor([1.0, 3.0, 1.0, 1.0, 2.0])
    repeated = torch.repeat_interleave(torch.arange(5), weights.long())
    expected = F.cross_entropy(logits[repeated], targets[repeated], weight=class_weight)
    got = weighted_cross_entropy(logits, targets, class_weight, weights)
    assert torch.allclose(got, expected)


def test_the_reviewed_mark_follows_its_cell_through_flips() -> None:
    torch.manual_seed(0)
    labels = torch.randint(0, 4, (16, 3, 5))
    reviewed = torch.where(torch.rand(16, 3, 5) < 0.3, labels, torch.full_like(labels, -1))
    marked = mark_reviewed(labels, reviewed, 4)
    images = torch.stack([labels, reviewed, labels], dim=1).float()  # the grid as pixels
    flipped_images, flipped = flip_grid(images, marked)
    got_labels, got_mask = split_marked(flipped, 4)
    assert torch.equal(got_labels, flipped_images[:, 0].long())
    assert torch.equal(got_mask, flipped_images[:, 1] >= 0)
    assert bool((got_labels != labels).any())  # some were flipped


def test_unlabelled_cells_stay_unlabelled_when_marked() -> None:
    reviewed = torch.tensor([[[-1, 2], [-1, -1]]])
    marked = mark_reviewed(reviewed, reviewed, 4)
    labels, mask = split_marked(marked, 4)
    assert labels.tolist() == [[[-1, 2], [-1, -1]]]
    assert mask.tolist() == [[[False, True], [False, False]]]


def test_reviews_pull_templates_towards_their_cells() -> None:
    templates = F.normalize(torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]), dim=1)
    features = torch.tensor([[0.0, 0, 1], [0, 0, 1], [0, 0, 1], [1, 0, 0]])
    reviewed = torch.tensor([1, 1, 1, -1])  # three cells of class 1 look like (0, 0, 1)
    few = blend_reviewed_templates(templates, features, reviewed, 3, prior=3.0)
    assert torch.allclose(few[1], F.normalize(torch.tensor([0.0, 0.5, 0.5]), dim=0))
    assert torch.equal(few[0], templates[0]) and torch.equal(few[2], templates[2])
    many = blend_reviewed_templates(templates, features, reviewed, 3, prior=0.01)
    assert float(many[1] @ torch.tensor([0.0, 0, 1])) > 0.99


def test_seaclip_mask_lines_up_with_the_patches(tmp_path: Path) -> None:
    survey = make_survey(tmp_path, images=3, rows=2, cols=2, cell_size=(32, 32), seed=5)
    paths = sorted(survey.root.rglob("*.png"))
    labels = {path: {(r, c): (r + c) % 4 for r in range(2) for c in range(2)} for path in paths}
    reviewed = {paths[1]: {(0, 1): 3}, paths[2]: {(1, 0): 0, (1, 1): 2}}
    mask = reviewed_mask(labels, reviewed)
    patches, _ = load_labelled_patches(labels, 2, 2, 32)
    assert mask.shape[0] == patches.shape[0] == 12
    # Order: paths sorted, cells sorted within each path.
    assert [i for i, m in enumerate(mask.tolist()) if m] == [5, 10, 11]


@pytest.mark.parametrize("weight", [0.0, -1.0, float("inf")])
def test_reviewed_weight_must_be_positive(tmp_path: Path, weight: float) -> None:
    with pytest.raises(TrainingError, match="reviewed_weight must be a positive number"):
        train_seafeats(tmp_path, out=tmp_path / "m.pt", reviewed_weight=weight)
