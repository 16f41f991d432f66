"""The int8 path: its accuracy gate, and quantizing an inference network."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from ml.bundle import new_bundle
from ml.ensemble import ensemble_logits
from ml.imageio import load_image
from ml.inference_plan import Variant
from ml.predictor import InferenceNetwork, pixels_to_tensor, whole_image_pixels
from ml.quantize import MAX_PROB_DIFF, Int8Unsupported, int8_gate, quantize_network

CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]


def _probs(rows: list[list[float]]) -> np.ndarray:
    return np.asarray(rows, dtype=np.float64)


def test_gate_passes_close_probabilities_with_the_same_argmax() -> None:
    fp32 = np.tile(_probs([[0.7, 0.1, 0.1, 0.1]]), (100, 1))
    gate = int8_gate(fp32, fp32 + np.array([-0.015, 0.005, 0.005, 0.005]))
    assert gate.passed and gate.reason == "passed"
    assert gate.patches == 100 and gate.agree == 1.0
    assert gate.max_prob_diff == pytest.approx(0.015)


def test_gate_fails_on_one_flip_in_fifty_and_on_a_large_difference() -> None:
    fp32 = np.tile(_probs([[0.52, 0.48, 0.0, 0.0]]), (50, 1))
    int8 = fp32.copy()
    int8[7] = [0.495, 0.505, 0.0, 0.0]  # within 0.02 but the argmax flips: 98 % < 99 %
    gate = int8_gate(fp32, int8)
    assert not gate.passed and gate.agree == pytest.approx(0.98)
    assert "same argmax on 98.0%" in gate.reason
    far = fp32.copy()
    far[:, 0] += MAX_PROB_DIFF + 0.01
    gate = int8_gate(fp32, far)
    assert not gate.passed and gate.agree == 1.0 and "probabilities differ" in gate.reason


def test_gate_refuses_arrays_that_do_not_match() -> None:
    with pytest.raises(ValueError, match="same shape"):
        int8_gate(np.zeros((4, 3)), np.zeros((4, 4)))
    with pytest.raises(ValueError):
        int8_gate(np.zeros((0, 4)), np.zeros((0, 4)))


def _network(seed: int) -> InferenceNetwork:
    torch.manual_seed(seed)
    bundle = new_bundle("seafeats", CLASSES, patch_size=32)
    bundle.model.eval()
    return InferenceNetwork(bundle, path="whole", rows=5, cols=8, variant=Variant(None, False))


def _photo_pixels(sample_photo: Path, flip: bool = False) -> torch.Tensor:
    array = whole_image_pixels(load_image(sample_photo).image, (256, 160))
    return pixels_to_tensor(array[:, ::-1] if flip else array, torch.device("cpu"))


def test_quantized_network_runs_int8_and_stays_near_fp32(sample_photo: Path) -> None:
    network = _network(1)
    calibration = [_photo_pixels(sample_photo), _photo_pixels(sample_photo, flip=True)]
    quantized = quantize_network(network, calibration)
    kinds = {type(module).__module__ for module in quantized.encoder.modules()}
    assert any("quantized" in kind for kind in kinds)  # int8 kernels, not fp32 ones
    assert network.encoder is not quantized.encoder  # the fp32 network is untouched
    with torch.inference_mode():
        pixels = _photo_pixels(sample_photo)
        probs = ensemble_logits([quantized(pixels)]).numpy()
        exact = network.encoder(network.normalise(pixels))
        approx = quantized.encoder(quantized.normalise(pixels))
    assert probs.shape == (40, 4) and np.allclose(probs.sum(axis=1), 1.0, atol=1e-5)
    # Random weights give near-tied logits that the ensemble's standardisation blows up,
    # so closeness is checked on the features (about 5 % off per layer-4 value with
    # random weights; wrong scales or a skipped calibration give far more); the bench
    # gates a trained model.
    assert approx.shape == exact.shape
    assert float((approx - exact).norm() / exact.norm()) < 0.1


def test_quantize_refuses_reduced_precision_and_no_calibration(sample_photo: Path) -> None:
    with pytest.raises(ValueError, match="at least one"):
        quantize_network(_network(2), [])
    torch.manual_seed(3)
    bundle = new_bundle("seafeats", CLASSES, patch_size=32)
    bf16 = InferenceNetwork(
        bundle, path="whole", rows=5, cols=8, variant=Variant(torch.bfloat16, True)
    )
    with pytest.raises(ValueError, match="fp32"):
        quantize_network(bf16, [_photo_pixels(sample_photo)])


def test_an_encoder_fx_cannot_trace_is_refused_by_name() -> None:
    """timm's "same" padding in EfficientNet-Lite0 branches on input sizes: no int8."""
    bundle = new_bundle("seafeats", CLASSES, patch_size=32, backbone="efficientnet_lite0")
    bundle.model.eval()
    network = InferenceNetwork(bundle, path="whole", rows=5, cols=8, variant=Variant(None, False))
    pixels = torch.randint(0, 256, (1, 3, 160, 256), dtype=torch.uint8)
    with pytest.raises(Int8Unsupported, match=r"torch\.fx can trace"):
        quantize_network(network, [pixels])
