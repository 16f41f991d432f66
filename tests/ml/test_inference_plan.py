"""Measured inference plans: folded BatchNorm, the plan file, and how variants are chosen."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from ml.bundle import ModelBundle, new_bundle
from ml.errors import SeagrassError
from ml.imageio import LoadedImage
from ml.inference_plan import (
    PlanCache,
    Variant,
    candidate_variants,
    default_plan_path,
    measure_variants,
    plan_key,
)
from ml.predictor import InferenceNetwork, Predictor

CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]
CPU = torch.device("cpu")


def _bundle(kind: str, seed: int, patch_size: int | None = 32) -> ModelBundle:
    torch.manual_seed(seed)
    bundle = new_bundle(kind, CLASSES, patch_size=patch_size)
    # Non-trivial BatchNorm statistics, so folding them has something to get wrong.
    for module in bundle.model.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
            module.weight.data.uniform_(0.5, 1.5)
            module.bias.data.uniform_(-0.2, 0.2)
    bundle.model.eval()
    return bundle


def _pixels(seed: int, n: int = 1, h: int = 64, w: int = 96) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, 3, h, w), dtype=torch.uint8, generator=generator)


def _reference_logits(bundle: ModelBundle, pixels: torch.Tensor, path: str) -> torch.Tensor:
    mean = torch.tensor(bundle.meta.mean).view(1, 3, 1, 1)
    std = torch.tensor(bundle.meta.std).view(1, 3, 1, 1)
    x = (pixels.float() / 255.0 - mean) / std
    with torch.no_grad():
        if path == "whole":
            return bundle.model.forward_grid(x, 5, 8).reshape(-1, len(CLASSES))
        return bundle.model(x)


@pytest.mark.parametrize("channels_last", [False, True])
@pytest.mark.parametrize("path", ["whole", "patch"])
def test_folded_batchnorm_equals_the_unfolded_model(path: str, channels_last: bool) -> None:
    bundle = _bundle("seafeats" if path == "whole" else "seaclip", 1)
    pixels = _pixels(2, n=1 if path == "whole" else 3, h=160 if path == "whole" else 48)
    network = InferenceNetwork(
        bundle, path=path, rows=5, cols=8, variant=Variant(None, channels_last)
    )
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in network.encoder.modules())
    with torch.no_grad():
        folded = network(pixels)
    expected = _reference_logits(bundle, pixels, path)
    assert folded.shape == expected.shape
    assert torch.allclose(folded, expected, rtol=1e-3, atol=1e-3)


def test_variant_names_round_trip_and_unknown_ones_are_refused() -> None:
    for variant in [Variant(None, False), Variant(None, True), Variant(torch.bfloat16, True)]:
        assert Variant.from_name(variant.name) == variant
    assert Variant(None, True).name == "fp32-channels_last"
    for bad in ["int4-contiguous", "fp32-sideways", "", "fp32"]:
        with pytest.raises(SeagrassError, match="unknown inference variant"):
            Variant.from_name(bad)


def test_candidates_never_include_bf16_without_hardware_for_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import ml.inference_plan as plan

    monkeypatch.setattr(plan, "autocast_dtype", lambda device: None)
    assert [v.name for v in candidate_variants("auto", CPU)] == [
        "fp32-contiguous",
        "fp32-channels_last",
    ]
    monkeypatch.setattr(plan, "autocast_dtype", lambda device: torch.bfloat16)
    assert "bf16-channels_last" in [v.name for v in candidate_variants("auto", CPU)]
    assert [v.name for v in candidate_variants("fp32", CPU)] == [
        "fp32-contiguous",
        "fp32-channels_last",
    ]
    assert [v.name for v in candidate_variants("bf16", CPU)] == ["bf16-channels_last"]
    with pytest.raises(SeagrassError):
        candidate_variants("fp8", CPU)


def test_near_ties_go_to_the_first_candidate(monkeypatch: pytest.MonkeyPatch) -> None:
    import ml.inference_plan as plan

    first, second = Variant(None, False), Variant(None, True)
    clock = iter([0.0, 1.0, 1.0, 1.97])  # second is 3 % faster: not a clear win
    monkeypatch.setattr(plan.time, "perf_counter", lambda: next(clock))
    chosen, _, seconds = measure_variants([first, second], lambda v: v.name, lambda: None)
    monkeypatch.undo()
    assert chosen == first and seconds[second.name] < seconds[first.name]


def test_measure_variants_picks_the_fastest_and_returns_its_output() -> None:
    slow, fast = Variant(None, False), Variant(None, True)
    calls: list[str] = []

    def run(variant: Variant) -> str:
        calls.append(variant.name)
        if variant == slow:
            total = 0.0
            for value in range(200_000):
                total += value
        return variant.name

    chosen, output, seconds = measure_variants([slow, fast], run, lambda: None)
    assert chosen == fast and output == fast.name
    assert set(seconds) == {slow.name, fast.name}
    assert seconds[fast.name] < seconds[slow.name]
    assert calls.count(fast.name) == 2  # a short call is timed twice (best of two)
    with pytest.raises(SeagrassError):
        measure_variants([], run, lambda: None)


def test_plan_file_is_written_once_and_reused_by_the_next_predictor(tmp_path: Path) -> None:
    plans = tmp_path / "plans.json"
    bundle = _bundle("seafeats", 3)
    image = LoadedImage(Image.new("RGB", (256, 160), (30, 90, 60)), 256, 160)
    first = Predictor([bundle], precision="fp32", plan_cache=plans)
    expected = first.predict(image)
    data = json.loads(plans.read_text())
    assert data["version"] == 1 and len(data["plans"]) == 1
    key, record = next(iter(data["plans"].items()))
    assert "1x3x160x256" in key and "whole" in key
    assert set(record["seconds"]) == {"fp32-contiguous", "fp32-channels_last"}
    chosen = record["variant"]
    assert first.variants_used() == {chosen}

    # Pin the file to the other layout: a new predictor must follow the file, not measure.
    other = "fp32-contiguous" if chosen == "fp32-channels_last" else "fp32-channels_last"
    data["plans"][key]["variant"] = other
    plans.write_text(json.dumps(data))
    second = Predictor([bundle], precision="fp32", plan_cache=plans)

    def no_measuring(*args: object) -> None:
        raise AssertionError("a cached plan must not be measured again")

    import ml.predictor

    original = ml.predictor.measure_variants
    ml.predictor.measure_variants = no_measuring  # type: ignore[assignment]
    try:
        again = second.predict(image)
    finally:
        ml.predictor.measure_variants = original
    assert second.variants_used() == {other}
    assert np.allclose(again.probs, expected.probs, atol=1e-4)


def test_each_input_shape_gets_its_own_plan(tmp_path: Path) -> None:
    plans = PlanCache(tmp_path / "plans.json")
    predictor = Predictor([_bundle("seaclip", 4)], precision="fp32", plan_cache=plans)
    predictor.predict(LoadedImage(Image.new("RGB", (256, 160)), 256, 160))
    predictor.predict(LoadedImage(Image.new("RGB", (300, 200)), 300, 200))
    ran = predictor.describe()["models"][0]["ran"]  # type: ignore[index]
    assert len(ran) == 1  # patches are resized to the bundle's 32 px: one shape
    native = Predictor([_bundle("seaclip", 4, None)], precision="fp32", plan_cache=plans)
    native.predict(LoadedImage(Image.new("RGB", (264, 170)), 264, 170))  # 33x34 px cells
    native.predict(LoadedImage(Image.new("RGB", (320, 200)), 320, 200))  # 40x40 px cells
    assert len(native.describe()["models"][0]["ran"]) == 2  # type: ignore[index]
    assert len(json.loads(plans.path.read_text())["plans"]) == 3


def test_a_broken_or_unwritable_plan_file_never_fails_prediction(tmp_path: Path) -> None:
    image = LoadedImage(Image.new("RGB", (256, 160), (200, 180, 120)), 256, 160)
    broken = tmp_path / "plans.json"
    broken.write_text('{"version": 1, "plans": {"x": ')  # cut short
    prediction = Predictor([_bundle("seafeats", 5)], precision="fp32", plan_cache=broken).predict(
        image
    )
    assert prediction.probs.shape == (40, 4)
    assert json.loads(broken.read_text())["version"] == 1  # rewritten whole

    foreign = tmp_path / "foreign.json"
    foreign.write_text(json.dumps({"version": 99, "plans": {"k": {"variant": "fp32-contiguous"}}}))
    assert PlanCache(foreign).lookup("k") is None
    bogus = tmp_path / "bogus.json"
    bogus.write_text(json.dumps({"version": 1, "plans": {"k": {"variant": "gpu-magic"}}}))
    assert PlanCache(bogus).lookup("k") is None

    blocker = tmp_path / "file"
    blocker.write_text("")
    unwritable = PlanCache(blocker / "plans.json")  # parent is a file: cannot be created
    unwritable.record("k", Variant(None, True), {"fp32-channels_last": 0.1})
    assert unwritable.lookup("k") == Variant(None, True)  # kept in memory


def test_default_plan_path_follows_xdg_cache_home(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert default_plan_path() == tmp_path / "seagrass" / "inference-plans.json"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert default_plan_path() == Path.home() / ".cache" / "seagrass" / "inference-plans.json"


def test_plan_key_names_device_shape_and_candidates_not_threads() -> None:
    candidates = candidate_variants("fp32", CPU)
    key = plan_key(CPU, "patch", (8, 3, 64, 64), candidates)
    assert "8x3x64x64" in key and "patch" in key and torch.__version__ in key
    assert "fp32-contiguous,fp32-channels_last" in key
    assert key != plan_key(CPU, "whole", (8, 3, 64, 64), candidates)
    # Processes with other thread budgets share one choice, so they agree on results.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert plan_key(CPU, "patch", (8, 3, 64, 64), candidates) == key
    finally:
        torch.set_num_threads(threads)
