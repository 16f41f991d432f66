"""Batched image augmentation on tensors (B, 3, H, W) with values in 0..1.

Every sample draws its own parameters but the work is done in a few batched tensor
ops (roi_align crops, grouped-conv blur, per-sample colour factors), which is much
faster on CPU than a Python loop of per-image transforms. Randomness comes from
torch's global generator, so seeding and checkpointed RNG state make runs repeat.

* :func:`simclr_views` - SimCLR's views: random resized crop, h+v flips, colour jitter
  and Gaussian blur.
* :func:`flip_grid` - random h/v flips of whole images with their cell-label grids
  (SeaFeats training).
* :func:`strong_whole_image` - the fine-tuning augmentation: per-channel colour gains,
  contrast, brightness, hue/saturation, blur, x/y scale and flips.
* :func:`water_cast` - water colour casts: per-channel gains, brightness and contrast,
  and flips; texture, hue and scale are left alone.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torchvision.ops import roi_align


def _uniform(n: int, low: float, high: float, device: torch.device) -> torch.Tensor:
    return torch.rand(n, device=device) * (high - low) + low


def _coin(n: int, p: float, device: torch.device) -> torch.Tensor:
    return torch.rand(n, device=device) < p


def random_resized_crop(
    images: torch.Tensor,
    size: int,
    scale: tuple[float, float] = (0.3, 1.0),
    ratio: tuple[float, float] = (3 / 4, 4 / 3),
) -> torch.Tensor:
    """One random crop per sample (area share ``scale``, aspect ``ratio``), resized to size."""
    b, _, h, w = images.shape
    device = images.device
    area = _uniform(b, *scale, device) * h * w
    log_ratio = _uniform(b, math.log(ratio[0]), math.log(ratio[1]), device)
    aspect = torch.exp(log_ratio)
    cw = torch.sqrt(area * aspect).clamp(1, w)
    ch = torch.sqrt(area / aspect).clamp(1, h)
    x0 = torch.rand(b, device=device) * (w - cw)
    y0 = torch.rand(b, device=device) * (h - ch)
    boxes = torch.stack(
        [torch.arange(b, device=device, dtype=images.dtype), x0, y0, x0 + cw, y0 + ch], dim=1
    ).to(images.dtype)
    return roi_align(
        images, boxes, output_size=size, spatial_scale=1.0, sampling_ratio=2, aligned=True
    )


def random_flips(images: torch.Tensor, p: float = 0.5) -> torch.Tensor:
    b = images.shape[0]
    h_flip = _coin(b, p, images.device)[:, None, None, None]
    v_flip = _coin(b, p, images.device)[:, None, None, None]
    images = torch.where(h_flip, images.flip(-1), images)
    return torch.where(v_flip, images.flip(-2), images)


def _grey(images: torch.Tensor) -> torch.Tensor:
    r, g, b = images[:, 0:1], images[:, 1:2], images[:, 2:3]
    return 0.299 * r + 0.587 * g + 0.114 * b


def adjust_hue(images: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """Rotate hue by ``shift`` (B,) turns (a YIQ rotation: cheap and batched)."""
    to_yiq = images.new_tensor(
        [[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]]
    )
    from_yiq = torch.linalg.inv(to_yiq)
    yiq = torch.einsum("ij,bjhw->bihw", to_yiq, images)
    angle = shift * 2 * math.pi
    cos, sin = torch.cos(angle)[:, None, None], torch.sin(angle)[:, None, None]
    i, q = yiq[:, 1], yiq[:, 2]
    rotated = torch.stack([yiq[:, 0], i * cos - q * sin, i * sin + q * cos], dim=1)
    return torch.einsum("ij,bjhw->bihw", from_yiq, rotated)


def colour_jitter(
    images: torch.Tensor,
    brightness: float = 0.4,
    contrast: float = 0.4,
    saturation: float = 0.4,
    hue: float = 0.1,
    p: float = 0.8,
) -> torch.Tensor:
    """SimCLR-style colour jitter, applied to each sample with probability ``p``."""
    b, device = images.shape[0], images.device
    apply = _coin(b, p, device)[:, None, None, None]
    out = images * _uniform(b, 1 - brightness, 1 + brightness, device)[:, None, None, None]
    mean = _grey(out).mean(dim=(1, 2, 3), keepdim=True)
    factor = _uniform(b, 1 - contrast, 1 + contrast, device)[:, None, None, None]
    out = (out - mean) * factor + mean
    grey = _grey(out)
    factor = _uniform(b, 1 - saturation, 1 + saturation, device)[:, None, None, None]
    out = (out - grey) * factor + grey
    out = adjust_hue(out, _uniform(b, -hue, hue, device))
    return torch.where(apply, out.clamp(0, 1), images)


def gaussian_blur(
    images: torch.Tensor, sigma_range: tuple[float, float], p: float = 0.5
) -> torch.Tensor:
    """Blur each sample (probability ``p``) with its own sigma: one grouped conv per axis."""
    b, c, h, w = images.shape
    device = images.device
    sigma = _uniform(b, *sigma_range, device)
    apply = _coin(b, p, device)
    radius = max(1, min(math.ceil(3 * sigma_range[1]), (min(h, w) - 1) // 2))
    offsets = torch.arange(-radius, radius + 1, device=device, dtype=images.dtype)
    kernel = torch.exp(-(offsets[None, :] ** 2) / (2 * sigma[:, None].to(images.dtype) ** 2))
    kernel = kernel / kernel.sum(dim=1, keepdim=True)
    identity = (offsets == 0).to(images.dtype).expand_as(kernel)
    kernel = torch.where(apply[:, None], kernel, identity)
    kernel = kernel.repeat_interleave(c, dim=0)  # (B*C, k)
    flat = images.reshape(1, b * c, h, w)
    flat = F.pad(flat, (radius, radius, radius, radius), mode="reflect")
    flat = F.conv2d(flat, kernel[:, None, None, :], groups=b * c)
    flat = F.conv2d(flat, kernel[:, None, :, None], groups=b * c)
    return flat.reshape(b, c, h, w)


def simclr_views(patches: torch.Tensor, crop_size: int, jitter: float = 0.4) -> torch.Tensor:
    """One SimCLR view of each patch: (B, 3, H, W) 0..1 -> (B, 3, crop, crop) 0..1.

    ``jitter`` is the colour jitter's strength: brightness, contrast and saturation
    factors in 1 +- jitter, hue shifts up to jitter / 4 (0 turns it off).
    """
    views = random_resized_crop(patches, crop_size)
    views = random_flips(views)
    if jitter > 0:
        views = colour_jitter(
            views, brightness=jitter, contrast=jitter, saturation=jitter, hue=jitter / 4
        )
    # The paper's blur range is for 132 px crops; scale it to the crop size.
    top = max(0.2, 2.0 * crop_size / 132)
    return gaussian_blur(views, (0.1, top), p=0.5)


def flip_grid(
    images: torch.Tensor, labels: torch.Tensor, p: float = 0.5
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random h/v flips of images (B, 3, H, W) and their cell grids (B, rows, cols)."""
    b = images.shape[0]
    h_flip = _coin(b, p, images.device)
    v_flip = _coin(b, p, images.device)
    images = torch.where(h_flip[:, None, None, None], images.flip(-1), images)
    labels = torch.where(h_flip[:, None, None], labels.flip(-1), labels)
    images = torch.where(v_flip[:, None, None, None], images.flip(-2), images)
    labels = torch.where(v_flip[:, None, None], labels.flip(-2), labels)
    return images, labels


def strong_whole_image(
    images: torch.Tensor, labels: torch.Tensor, scale: tuple[float, float] = (0.8, 1.2)
) -> tuple[torch.Tensor, torch.Tensor]:
    """Fine-tuning augmentation of whole images with their cell grids (FloatyBoat case).

    Colour-channel gains, contrast, brightness, hue/saturation and blur per sample;
    one x and one y scale for the batch (the grid stretches with the image, so cell
    labels stay put); flips per sample (cell labels flip with them).
    """
    b, _, h, w = images.shape
    device = images.device
    gains = _uniform(b * 3, 0.85, 1.15, device).view(b, 3, 1, 1)
    out = (images * gains).clamp(0, 1)
    out = colour_jitter(out, brightness=0.3, contrast=0.3, saturation=0.3, hue=0.05, p=0.9)
    out = gaussian_blur(out, (0.1, 1.5), p=0.3)
    sx, sy = (float(v) for v in _uniform(2, *scale, device))
    size = (max(labels.shape[1], round(h * sy)), max(labels.shape[2], round(w * sx)))
    if size != (h, w):
        out = F.interpolate(out, size=size, mode="bilinear", align_corners=False, antialias=True)
    return flip_grid(out.clamp(0, 1), labels)


def water_cast(images: torch.Tensor, labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Whole images with their cell grids under another water colour: each sample's
    channels scaled apart (red 0.6-1.2, green and blue 0.8-1.25, as water absorbs red
    first), brightness and contrast moved by up to 20 %, and random flips."""
    b = images.shape[0]
    device = images.device
    low = images.new_tensor([0.6, 0.8, 0.8]).view(1, 3, 1, 1)
    high = images.new_tensor([1.2, 1.25, 1.25]).view(1, 3, 1, 1)
    gains = low + torch.rand(b, 3, 1, 1, device=device) * (high - low)
    out = colour_jitter(
        (images * gains).clamp(0, 1), brightness=0.2, contrast=0.2, saturation=0.0, hue=0.0, p=1.0
    )
    return flip_grid(out, labels)
