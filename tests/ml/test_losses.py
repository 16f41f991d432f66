"""Losses on hand-made tensors with answers worked out by hand."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from ml.losses import class_templates, nt_xent, refine_pseudo_labels, template_pseudo_labels
from ml.training.seafeats_labels import pseudo_label_cells, pseudo_label_stats


def _reference_nt_xent(z1: torch.Tensor, z2: torch.Tensor, t: float) -> float:
    """NT-Xent written as the SimCLR paper's sum over positive pairs, one at a time."""
    z = F.normalize(torch.cat([z1, z2]), dim=1)
    n = z.shape[0]
    b = n // 2
    total = 0.0
    for i in range(n):
        j = (i + b) % n
        sims = [math.exp(float(z[i] @ z[k]) / t) for k in range(n) if k != i]
        total += -math.log(math.exp(float(z[i] @ z[j]) / t) / sum(sims))
    return total / n


@pytest.mark.parametrize(("batch", "t"), [(2, 0.5), (5, 1.0), (5, 0.07)])
def test_identical_orthonormal_views(batch: int, t: float) -> None:
    # Positive cosine 1, the other 2B-2 views cosine 0:
    # loss = -log(e^(1/t) / (e^(1/t) + 2B - 2)) = log(1 + (2B - 2) e^(-1/t)),
    # about 1.2e-6 at the paper's t = 0.07 (float32 resolves that only to ~1e-7).
    z = torch.eye(batch, 8)
    expected = math.log(1 + (2 * batch - 2) * math.exp(-1 / t))
    assert nt_xent(z, z.clone(), t).item() == pytest.approx(expected, rel=1e-5, abs=2e-7)


def test_orthogonal_views_are_chance_level() -> None:
    # Every cosine 0: each view is one of 2B-1 equally likely candidates.
    batch = 4
    eye = torch.eye(2 * batch)
    loss = nt_xent(eye[:batch], eye[batch:], 0.07)
    assert loss.item() == pytest.approx(math.log(2 * batch - 1), rel=1e-6)


def test_collapsed_embeddings_are_chance_level_too() -> None:
    z = torch.ones(3, 4)
    assert nt_xent(z, z, 0.5).item() == pytest.approx(math.log(5), rel=1e-6)


def test_matches_the_pairwise_definition_and_ignores_scale() -> None:
    torch.manual_seed(0)
    z1, z2 = torch.randn(6, 16), torch.randn(6, 16)
    assert nt_xent(z1, z2, 0.3).item() == pytest.approx(_reference_nt_xent(z1, z2, 0.3), rel=1e-5)
    assert nt_xent(3 * z1, 0.5 * z2, 0.3).item() == pytest.approx(nt_xent(z1, z2, 0.3).item())


def test_nt_xent_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="views"):
        nt_xent(torch.ones(3, 4), torch.ones(2, 4))
    with pytest.raises(ValueError, match="temperature"):
        nt_xent(torch.ones(3, 4), torch.ones(3, 4), temperature=0)


def test_nt_xent_gradient_pulls_partners_together() -> None:
    torch.manual_seed(1)
    z1 = torch.randn(4, 8, requires_grad=True)
    z2 = torch.randn(4, 8)
    before = F.cosine_similarity(z1, z2).mean().item()
    optimizer = torch.optim.SGD([z1], lr=1.0)
    for _ in range(50):
        optimizer.zero_grad()
        nt_xent(z1, z2, 0.5).backward()
        optimizer.step()
    assert F.cosine_similarity(z1, z2).mean().item() > before + 0.2


# Background template along x, the class-1 template along y; a feature at angle a
# from x has cos a to background and sin a to class 1.
BG = torch.tensor([1.0, 0.0, 0.0])
C1 = torch.tensor([0.0, 1.0, 0.0])


def _at(degrees: float) -> torch.Tensor:
    a = math.radians(degrees)
    return torch.tensor([math.cos(a), math.sin(a), 0.0])


def test_templates_are_normalised_class_means() -> None:
    features = torch.stack([_at(0), _at(20), _at(90), _at(70), torch.tensor([0, 0, 5.0])])
    classes = torch.tensor([0, 0, 1, 1, -1])  # the last cell is left out
    templates, present = class_templates(features, classes, 3)
    assert torch.allclose(templates[0], _at(10), atol=1e-6)
    assert torch.allclose(templates[1], _at(80), atol=1e-6)
    assert present.tolist() == [True, True, False]
    assert torch.equal(templates[2], torch.zeros(3))


def test_template_comparison_picks_the_closer_template() -> None:
    templates = torch.stack([BG, C1])
    features = torch.stack([_at(10), _at(40), _at(50), _at(80), _at(10)])
    image_labels = torch.tensor([1, 1, 1, 1, 0])
    labels = template_pseudo_labels(features, image_labels, templates)
    # 10 and 40 degrees are closer to background, 50 and 80 to the class; cells of a
    # background image are background whatever they look like.
    assert labels.tolist() == [0, 0, 1, 1, 0]


def test_threshold_rule_adds_background_cells() -> None:
    templates = torch.stack([BG, C1])
    # cos to background: 50 deg -> 0.643, 60 deg -> 0.5, 80 deg -> 0.17
    features = torch.stack([_at(50), _at(60), _at(80)])
    image_labels = torch.tensor([1, 1, 1])
    assert template_pseudo_labels(features, image_labels, templates).tolist() == [1, 1, 1]
    with_rule = template_pseudo_labels(features, image_labels, templates, threshold=0.6)
    assert with_rule.tolist() == [0, 1, 1]


def test_parallel_features_collapse_under_the_threshold_rule() -> None:
    # The trap of a random encoder: every feature within a few degrees of every other.
    torch.manual_seed(0)
    base = F.normalize(torch.randn(64), dim=0)
    features = F.normalize(base + 0.05 * torch.randn(200, 64), dim=1).view(10, 4, 5, 64)
    image_labels = torch.tensor([0, 0, 1, 1, 1, 2, 2, 2, 1, 2])
    reviewed = torch.full((10, 4, 5), -1)
    pseudo, _ = pseudo_label_cells(features, image_labels, reviewed, 3, threshold=0.6)
    stats = pseudo_label_stats(pseudo, image_labels, reviewed, ["Background", "A", "B"])
    assert stats["seagrass_cells_to_background"] == 1.0
    assert stats["classes_lost"] == ["A", "B"]
    pseudo, _ = pseudo_label_cells(features, image_labels, reviewed, 3, threshold=None)
    stats = pseudo_label_stats(pseudo, image_labels, reviewed, ["Background", "A", "B"])
    assert stats["seagrass_cells_to_background"] < 0.95


def test_reviewed_cells_override_exactly_their_pseudo_labels() -> None:
    # One image of class 1 with a 1x4 grid: two background-like cells, two class-like.
    features = torch.stack([_at(5), _at(10), _at(85), _at(80)]).view(1, 1, 4, 3)
    bg_image = torch.stack([_at(0)] * 4).view(1, 1, 4, 3)
    features = torch.cat([bg_image, features])
    image_labels = torch.tensor([0, 1])
    none = torch.full((2, 1, 4), -1)
    plain, _ = pseudo_label_cells(features, image_labels, none, 2, threshold=None)
    assert plain[1, 0].tolist() == [0, 0, 1, 1]
    reviewed = none.clone()
    reviewed[1, 0, 0] = 1  # a human says this background-looking cell is seagrass
    reviewed[1, 0, 3] = 0  # and this one is background
    mixed, _ = pseudo_label_cells(features, image_labels, reviewed, 2, threshold=None)
    assert mixed[1, 0].tolist() == [1, 0, 1, 0]
    assert torch.equal(mixed[0], plain[0])


def _image_with_background_cells() -> tuple[torch.Tensor, torch.Tensor]:
    """Four background-image cells at 0 degrees; one class-1 image whose cells at 10-40
    degrees are seabed and at 80-90 degrees seagrass."""
    angles = [0, 0, 0, 0, 10, 20, 30, 40, 80, 85, 90]
    return torch.stack([_at(a) for a in angles]), torch.tensor([0] * 4 + [1] * 7)


def test_refined_templates_move_the_boundary_until_it_settles() -> None:
    features, image_labels = _image_with_background_cells()
    templates, _ = class_templates(features, image_labels, 2)
    # The class template averages all seven cells (about 50.6 degrees), so the boundary
    # sits near 25 degrees and the seabed cells at 30 and 40 are taken for seagrass.
    first, same = refine_pseudo_labels(features, image_labels, templates, rounds=0)
    assert first.tolist() == [0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 1]
    assert torch.equal(first, template_pseudo_labels(features, image_labels, templates))
    assert torch.equal(same, templates)
    # Round 1: class template of {30..90} (about 65), background of {0 x4, 10, 20}
    # (about 5): 30 goes. Round 2: {40..90} (about 74) against about 9: 40 goes.
    # Round 3 changes nothing.
    one, _ = refine_pseudo_labels(features, image_labels, templates, rounds=1)
    assert one.tolist() == [0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1]
    settled, refined = refine_pseudo_labels(features, image_labels, templates, rounds=20)
    assert settled.tolist() == [0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1]
    assert torch.allclose(refined[1], _at(85), atol=1e-5)
    # The templates returned are the ones that give the labels returned.
    assert torch.equal(template_pseudo_labels(features, image_labels, refined), settled)


def test_refinement_keeps_fixed_cells_and_never_loses_a_class() -> None:
    features, image_labels = _image_with_background_cells()
    templates, _ = class_templates(features, image_labels, 2)
    fixed = torch.full_like(image_labels, -1)
    fixed[7] = 1  # a reviewer says the 40-degree cell is seagrass
    labels, _ = refine_pseudo_labels(features, image_labels, templates, rounds=20, fixed=fixed)
    assert labels[7] == 1 and labels[6] == 0
    # A class whose cells all look like background keeps its last template instead
    # of a zero one (which would turn every cell of its images background for good).
    bg_like = torch.stack([_at(0)] * 4 + [_at(a) for a in (1, 2, 3)])
    three = torch.tensor([0] * 4 + [1] * 3)
    start = torch.stack([_at(0), _at(60)])
    labels, kept = refine_pseudo_labels(bg_like, three, start, rounds=5)
    assert labels.tolist() == [0] * 7
    assert torch.equal(kept[1], start[1])


def test_pseudo_label_cells_refines_when_asked() -> None:
    # Image 0: seven background cells at 0 degrees; image 1 (class 1): the cells of
    # the example above, as 1 x 7 grids.
    angles = [[0] * 7, [10, 20, 30, 40, 80, 85, 90]]
    grid = torch.stack([torch.stack([_at(a) for a in row]) for row in angles]).view(2, 1, 7, 3)
    labels = torch.tensor([0, 1])
    none = torch.full((2, 1, 7), -1)
    plain, _ = pseudo_label_cells(grid, labels, none, 2, threshold=None)
    refined, _ = pseudo_label_cells(grid, labels, none, 2, threshold=None, refine_rounds=20)
    assert plain[1, 0].tolist() == [0, 0, 1, 1, 1, 1, 1]
    assert refined[1, 0].tolist() == [0, 0, 0, 0, 1, 1, 1]
    assert refined[0, 0].tolist() == [0] * 7


def test_present_rule_lets_a_cell_take_a_second_seagrass_class() -> None:
    templates = torch.eye(3)  # background, class 1, class 2
    # Three cells of an image tagged 1: one like 1, one like 2, one like the seabed.
    features = torch.tensor([[0.1, 1.0, 0.0], [0.1, 0.2, 1.0], [1.0, 0.1, 0.2]])
    tags = torch.ones(3, dtype=torch.long)
    every = template_pseudo_labels(features, tags, templates)
    present = template_pseudo_labels(features, tags, templates, tag_rule="present")
    assert every.tolist() == [1, 1, 0]
    assert present.tolist() == [1, 2, 0]
    # Background photos stay background under either rule.
    zero = torch.zeros(3, dtype=torch.long)
    assert template_pseudo_labels(features, zero, templates, tag_rule="present").tolist() == [0] * 3
