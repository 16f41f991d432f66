import math

import pytest
import torch

from ml.ensemble import ensemble_logits, standardise_logits


def _softmax(values: list[float]) -> list[float]:
    exps = [math.exp(v) for v in values]
    return [e / sum(exps) for e in exps]


def test_one_model_is_the_softmax_of_its_standardised_logits() -> None:
    logits = torch.tensor([[2.0, 0.0, 0.0, -2.0]])
    # mean 0, population std sqrt(2): standardised (sqrt2, 0, 0, -sqrt2)
    root2 = math.sqrt(2.0)
    expected = _softmax([root2, 0.0, 0.0, -root2])
    assert ensemble_logits([logits])[0].tolist() == pytest.approx(expected, abs=1e-6)


def test_two_models_average_standardised_logits() -> None:
    a = torch.tensor([[3.0, 1.0, 1.0, 1.0]])  # mean 1.5, std sqrt(0.75)
    b = torch.tensor([[0.0, 0.0, 0.0, 40.0]])  # mean 10, std sqrt(300)
    sa = [(v - 1.5) / math.sqrt(0.75) for v in (3.0, 1.0, 1.0, 1.0)]
    sb = [(v - 10.0) / math.sqrt(300.0) for v in (0.0, 0.0, 0.0, 40.0)]
    expected = _softmax([(x + y) / 2 for x, y in zip(sa, sb, strict=True)])
    assert ensemble_logits([a, b])[0].tolist() == pytest.approx(expected, abs=1e-6)


def test_a_model_with_huge_logits_does_not_dominate() -> None:
    small = torch.tensor([[1.0, 0.0, -1.0]])
    # same ranking, 1000x the scale: standardisation makes them equal votes
    assert torch.allclose(ensemble_logits([small * 1000 + 7]), ensemble_logits([small]))
    opposite = ensemble_logits([small, -small * 1000])
    assert torch.allclose(opposite, torch.full((1, 3), 1 / 3), atol=1e-6)


def test_flat_logits_have_no_opinion_instead_of_nan() -> None:
    flat = torch.tensor([[5.0, 5.0, 5.0, 5.0], [1.0, 2.0, 3.0, 4.0]])
    assert torch.all(standardise_logits(flat)[0] == 0)
    probs = ensemble_logits([flat])
    assert torch.isfinite(probs).all()
    assert torch.allclose(probs[0], torch.full((4,), 0.25))


def test_rows_are_probabilities_for_any_number_of_models() -> None:
    generator = torch.Generator().manual_seed(0)
    models = [torch.randn(40, 4, generator=generator) * (k + 1) for k in range(5)]
    for count in (1, 2, 3, 5):
        probs = ensemble_logits(models[:count])
        assert probs.shape == (40, 4)
        assert torch.allclose(probs.sum(dim=1), torch.ones(40), atol=1e-6)
        assert (probs > 0).all()


def test_bf16_logits_are_accepted_and_give_fp32() -> None:
    logits = torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.bfloat16)
    assert ensemble_logits([logits]).dtype == torch.float32


def test_bad_shapes_are_refused() -> None:
    with pytest.raises(ValueError, match="at least one"):
        ensemble_logits([])
    with pytest.raises(ValueError, match="same shape"):
        ensemble_logits([torch.zeros(2, 4), torch.zeros(2, 3)])
    with pytest.raises(ValueError, match=r"\(N, C\)"):
        ensemble_logits([torch.zeros(2, 3, 4)])
