"""CLIP loading: a local checkpoint through open_clip's factory, and the offline error."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
import torch
from PIL import Image

from ml.cli import main as cli_main
from ml.clip.loader import (
    CLI_FLAG,
    SERVICE_SETTING,
    ClipError,
    ClipWeightsUnavailable,
    _tag_cached,
    load_clip,
)
from tests.support.tiny_clip import TINY_NAME, TinyClip, build_tiny_clip

# The offline path must fail within seconds; open_clip's own retries take ~50 s.
OFFLINE_LIMIT_S = 15.0


@pytest.fixture(scope="module")
def tiny_clip(tmp_path_factory: pytest.TempPathFactory) -> TinyClip:
    return build_tiny_clip(tmp_path_factory.mktemp("tiny-clip"))


@pytest.fixture
def no_hub(monkeypatch: pytest.MonkeyPatch) -> None:
    """No network for the hub whatever the machine: offline mode, and a dead endpoint."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_ENDPOINT", "http://127.0.0.1:9")


def test_local_checkpoint_loads_its_weights(tiny_clip: TinyClip) -> None:
    clip = load_clip(str(tiny_clip.config), str(tiny_clip.checkpoint), device="cpu")
    assert clip.model_name == TINY_NAME
    assert clip.weights_id.startswith("sha256:") and len(clip.weights_id) == 71
    state = clip.model.state_dict()
    for key, value in tiny_clip.state.items():
        assert torch.equal(state[key], value), key  # the file's weights, not a fresh init
    text = clip.encode_text(["a photo of sand", "a photo of seagrass"])
    assert text.shape == (2, 32)
    assert torch.allclose(text.norm(dim=1), torch.ones(2), atol=1e-5)
    image = clip.preprocess(_grey_image())
    assert image.shape == (3, 32, 32)  # CLIP's own preprocess at the model's input size
    features = clip.encode_images(image[None])
    assert features.shape == (1, 32)
    assert 1.0 < clip.logit_scale <= 100.0


def test_registered_name_works_like_a_builtin(tiny_clip: TinyClip) -> None:
    # After the config is known to open_clip, the plain name loads as 'ViT-B-32' would.
    load_clip(str(tiny_clip.config), str(tiny_clip.checkpoint), device="cpu")
    clip = load_clip(TINY_NAME, tiny_clip.checkpoint, device="cpu")
    assert clip.identity.startswith(f"{TINY_NAME}:sha256:")


def test_openai_offline_fails_fast_in_one_line(no_hub: None, tmp_path: Path) -> None:
    started = time.perf_counter()
    with pytest.raises(ClipWeightsUnavailable) as info:
        load_clip("ViT-B-32", "openai", device="cpu", cache_dir=tmp_path)
    assert time.perf_counter() - started < OFFLINE_LIMIT_S
    message = str(info.value)
    assert "\n" not in message
    assert "could not be downloaded (offline?)" in message
    assert CLI_FLAG in message and SERVICE_SETTING in message


def test_unreachable_hub_is_detected_without_offline_flag(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    # Nothing listens on port 9: the probe fails at once and open_clip is not retried.
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.delenv("TRANSFORMERS_OFFLINE", raising=False)
    monkeypatch.setenv("HF_ENDPOINT", "http://127.0.0.1:9")
    started = time.perf_counter()
    with pytest.raises(ClipWeightsUnavailable, match="offline"):
        load_clip("ViT-B-32", "openai", device="cpu", cache_dir=tmp_path, probe_timeout_s=2.0)
    assert time.perf_counter() - started < OFFLINE_LIMIT_S


def test_cached_tag_is_found_without_network(tmp_path: Path) -> None:
    from open_clip import get_pretrained_cfg

    cfg = get_pretrained_cfg("ViT-B-32", "openai")
    repo_id = cfg["hf_hub"].rstrip("/")
    assert not _tag_cached(cfg, str(tmp_path))
    repo = tmp_path / ("models--" + repo_id.replace("/", "--"))
    (repo / "refs").mkdir(parents=True)
    commit = "0" * 40
    (repo / "refs" / "main").write_text(commit, encoding="utf-8")
    snapshot = repo / "snapshots" / commit
    snapshot.mkdir(parents=True)
    (snapshot / "open_clip_model.safetensors").write_bytes(b"x")
    assert _tag_cached(cfg, str(tmp_path))


def test_cli_offline_error_is_one_line(
    no_hub: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "data" / "Background").mkdir(parents=True)
    _grey_image().save(tmp_path / "data" / "Background" / "a.png")
    out = tmp_path / "cells.csv"
    argv = ["pseudo-label", "--data", str(tmp_path / "data"), "--out", str(out)]
    code = cli_main([*argv, "--clip-cache-dir", str(tmp_path / "cache")])
    err = capsys.readouterr().err.strip()
    assert code == 1
    assert len(err.splitlines()) == 1
    assert "could not be downloaded" in err and "--clip-pretrained" in err
    assert not out.exists()


def test_bad_sources_get_clear_errors(tiny_clip: TinyClip, tmp_path: Path) -> None:
    with pytest.raises(ClipError, match="unknown CLIP architecture"):
        load_clip("ViT-Nonsense-1", "openai")
    with pytest.raises(ClipError, match="checkpoint file not found"):
        load_clip("ViT-B-32", str(tmp_path / "missing.pt"))
    with pytest.raises(ClipError, match="unknown CLIP weights 'nosuchtag'"):
        load_clip("ViT-B-32", "nosuchtag")
    with pytest.raises(ClipError, match="model config not found"):
        load_clip(str(tmp_path / "missing.json"), "openai")
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ClipError) as info:
        load_clip(str(tiny_clip.config), str(garbage), device="cpu")
    assert "\n" not in str(info.value)
    # A checkpoint of another architecture does not fit.
    other = tmp_path / "other.pt"
    torch.save({"visual.proj": torch.zeros(3, 3)}, other)
    with pytest.raises(ClipError, match="cannot load CLIP"):
        load_clip(str(tiny_clip.config), str(other), device="cpu")


def _grey_image() -> Image.Image:
    return Image.new("RGB", (90, 70), (120, 130, 110))


def test_cached_tag_loads_offline_without_retries(
    tiny_clip: TinyClip, no_hub: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A tag whose weights are in the hub cache loads at once with no network at all."""
    import open_clip.pretrained as pretrained_module

    repo_id = "seagrass-test/tiny-clip"
    tag_cfg = pretrained_module._pcfg(hf_hub=f"{repo_id}/")
    monkeypatch.setitem(pretrained_module._PRETRAINED, TINY_NAME, {"cachedtag": tag_cfg})
    load_clip(str(tiny_clip.config), str(tiny_clip.checkpoint), device="cpu")  # registers
    # Lay the weights out as huggingface_hub caches a download.
    repo = tmp_path / ("models--" + repo_id.replace("/", "--"))
    commit = "1" * 40
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(commit, encoding="utf-8")
    (repo / "snapshots" / commit).mkdir(parents=True)
    torch.save(tiny_clip.state, repo / "snapshots" / commit / "open_clip_pytorch_model.bin")
    from huggingface_hub import constants

    offline_before = constants.HF_HUB_OFFLINE
    started = time.perf_counter()
    clip = load_clip(TINY_NAME, "cachedtag", device="cpu", cache_dir=tmp_path)
    assert time.perf_counter() - started < OFFLINE_LIMIT_S
    assert clip.weights_id == "cachedtag"
    state = clip.model.state_dict()
    for key, value in tiny_clip.state.items():
        assert torch.equal(state[key], value), key
    assert offline_before == constants.HF_HUB_OFFLINE  # the offline switch is undone
