"""int8 inference networks (PyTorch's x86 quantization) and the gate they must pass.

int8 is only worth offering where it is faster *and* agrees with fp32: the same
argmax on at least 99 % of patches and ensemble probabilities within 0.02. Whether it
is faster depends on the CPU (int8 matrix units such as AMX or VNNI make it several
times faster; AVX2 alone much less), so that is measured, never assumed; the accuracy
half is :func:`int8_gate`.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch
from torch.ao.quantization import get_default_qconfig_mapping
from torch.ao.quantization.quantize_fx import convert_fx, prepare_fx

from ml.predictor import InferenceNetwork

MIN_SAME_ARGMAX = 0.99
MAX_PROB_DIFF = 0.02
QUANTIZATION_ENGINE = "x86"


class Int8Unsupported(ValueError):
    """The encoder cannot be quantized here (e.g. control flow FX cannot trace)."""


@dataclass(frozen=True)
class Int8Gate:
    """How int8 probabilities compare with fp32 ones, and whether that is good enough."""

    patches: int
    agree: float  # share of patches with the same argmax
    max_prob_diff: float

    @property
    def passed(self) -> bool:
        return self.agree >= MIN_SAME_ARGMAX and self.max_prob_diff <= MAX_PROB_DIFF

    @property
    def reason(self) -> str:
        if self.passed:
            return "passed"
        failures = []
        if self.agree < MIN_SAME_ARGMAX:
            failures.append(
                f"same argmax on {100 * self.agree:.1f}% < {100 * MIN_SAME_ARGMAX:.0f}%"
            )
        if self.max_prob_diff > MAX_PROB_DIFF:
            failures.append(f"probabilities differ by {self.max_prob_diff:.3f} > {MAX_PROB_DIFF}")
        return "; ".join(failures)


def int8_gate(fp32_probs: np.ndarray, int8_probs: np.ndarray) -> Int8Gate:
    """Compare (N, C) ensemble probabilities of the same patches."""
    if fp32_probs.shape != int8_probs.shape or fp32_probs.ndim != 2 or not len(fp32_probs):
        raise ValueError(
            f"need two (N, C) arrays of the same shape, got {fp32_probs.shape}, {int8_probs.shape}"
        )
    same = fp32_probs.argmax(axis=1) == int8_probs.argmax(axis=1)
    return Int8Gate(
        patches=len(same),
        agree=float(same.mean()),
        max_prob_diff=float(np.abs(fp32_probs - int8_probs).max()),
    )


def quantize_network(
    network: InferenceNetwork, calibration: Iterable[torch.Tensor]
) -> InferenceNetwork:
    """A copy of an fp32 ``network`` whose encoder runs in int8.

    ``calibration`` holds uint8 pixel batches shaped like the network's inputs; the
    observers see them normalised exactly as ``network`` normalises. The head stays
    fp32, as in every other variant.
    """
    if network.dtype is not None:
        raise ValueError("quantize an fp32 network")
    if torch.backends.quantized.engine != QUANTIZATION_ENGINE:
        raise RuntimeError(
            f"int8 needs torch's {QUANTIZATION_ENGINE!r} quantized engine, this process uses "
            f"{torch.backends.quantized.engine!r}"
        )
    batches = list(calibration)
    if not batches:
        raise ValueError("int8 calibration needs at least one input batch")
    quantized = copy.deepcopy(network).eval()
    example = quantized.normalise(batches[0])
    with warnings.catch_warnings():
        # FX quantization announces its own future deprecation on every call.
        warnings.simplefilter("ignore")
        try:
            prepared = prepare_fx(
                quantized.encoder, get_default_qconfig_mapping(QUANTIZATION_ENGINE), (example,)
            )
        except torch.fx.proxy.TraceError as exc:
            # timm's "same" padding branches on input sizes (EfficientNet-Lite0).
            raise Int8Unsupported(
                f"int8 needs an encoder torch.fx can trace; {type(quantized.encoder).__name__} "
                f"cannot be: {exc}"
            ) from exc
        with torch.no_grad():
            for pixels in batches:
                prepared(quantized.normalise(pixels))
        quantized.encoder = convert_fx(prepared)
    return quantized
