"""Water-cast augmentation: colours move, texture and cell labels stay with the image."""

from __future__ import annotations

import torch

from ml.augment import water_cast


def test_water_cast_moves_colours_and_keeps_texture_and_labels() -> None:
    torch.manual_seed(0)
    images = torch.rand(6, 3, 40, 64) * 0.6 + 0.2
    labels = torch.arange(6 * 5 * 8).view(6, 5, 8)
    out, out_labels = water_cast(images, labels)
    assert out.shape == images.shape and out_labels.shape == labels.shape
    assert float(out.min()) >= 0.0 and float(out.max()) <= 1.0
    for i in range(6):
        # The grid went through the image's flips: undo them the same way on both.
        found = False
        for dims in ((), (-1,), (-2,), (-1, -2)):
            grid = labels[i].flip(list(dims)) if dims else labels[i]
            if torch.equal(grid, out_labels[i]):
                image = images[i].flip(list(dims)) if dims else images[i]
                found = True
        assert found, "labels were flipped like no image flip"
        for channel in range(3):
            a, b = image[channel].flatten(), out[i, channel].flatten()
            correlation = torch.corrcoef(torch.stack([a, b]))[0, 1]
            assert correlation > 0.95  # the same texture, in another colour (a few clip)
    # Red is absorbed first: over many photos its gain spreads lower than the others'.
    grey = torch.full((400, 3, 4, 4), 0.5)
    cast, _ = water_cast(grey, torch.zeros(400, 1, 1, dtype=torch.long))
    means = cast.mean(dim=(2, 3))
    assert float(means[:, 0].mean()) < float(means[:, 1].mean())
    assert float(means.std(dim=0).min()) > 0.02  # the casts do vary
