"""Where and how a trainer runs: device, precision, thread budget and seeds."""

from __future__ import annotations

import contextlib
import random
from collections.abc import Iterator
from typing import Any, TypeVar

import numpy as np
import torch
from torch import nn

from ml.device import autocast_dtype, pick_device
from ml.errors import TrainingError


def resolve_device(name: str | None) -> torch.device:
    """The device to train on; a clear error when CUDA is asked for but absent."""
    try:
        device = pick_device(name)
    except RuntimeError as exc:
        raise TrainingError(f"unknown device {name!r}: {exc}") from exc
    if device.type == "cuda" and not torch.cuda.is_available():
        raise TrainingError(f"device {name!r} requested but CUDA is not available here")
    if device.type not in ("cpu", "cuda"):
        raise TrainingError(f"unsupported device {name!r}; use cpu or cuda")
    return device


ModelT = TypeVar("ModelT", bound=nn.Module)


def place_model(model: ModelT, device: torch.device) -> ModelT:
    """Move a model to the training device with channels-last convolution weights.

    oneDNN's CPU convolutions, the depthwise ones above all, run faster on that layout:
    ``bench/precision.py`` timed one SeaFeats step (EfficientNet-Lite0, batch 3 at 64 px
    cells, fp32) at 1.37 s against 2.19 s contiguous on a 2-core AVX-512 Xeon. Outputs
    follow the weights' layout; the maths is the same.
    """
    model.to(device)
    model.to(memory_format=torch.channels_last)
    return model


def autocast(device: torch.device, enabled: bool = True) -> contextlib.AbstractContextManager[Any]:
    """Mixed precision where it pays: CUDA AMP, CPU bf16 on processors with bf16 units."""
    dtype = autocast_dtype(device) if enabled else None
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)


def grad_scaler(device: torch.device, enabled: bool = True) -> torch.amp.GradScaler:
    """A loss scaler, active only for fp16 on CUDA (bf16 needs none)."""
    active = enabled and device.type == "cuda" and autocast_dtype(device) == torch.float16
    return torch.amp.GradScaler(device.type, enabled=active)


def optimizer_step(
    optimizer: torch.optim.Optimizer, scaler: torch.amp.GradScaler, loss: torch.Tensor
) -> None:
    """Backpropagate ``loss`` through the loss scaler and take one optimizer step."""
    optimizer.zero_grad(set_to_none=True)
    scaler.scale(loss).backward()
    scaler.step(optimizer)
    scaler.update()


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch, so CPU runs repeat exactly."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)
    if torch.cuda.is_available():
        torch.cuda.manual_seed_all(seed)


@contextlib.contextmanager
def torch_threads(num_threads: int | None) -> Iterator[None]:
    """Run with a thread budget (processes sharing cores slow each other badly)."""
    if not num_threads:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(num_threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)
