"""Load a CLIP model through open_clip's own factory, from a tag or a local file.

``pretrained`` is either an open_clip tag (``"openai"``) or a path to a local
checkpoint; both go through ``open_clip.create_model_and_transforms``, so a test's tiny
local checkpoint exercises the same code as the real weights.

Without internet, open_clip's hub download retries for most of a minute before it
fails. So for a tag we first check, with a short bounded probe, whether the hub is
reachable at all; when it is not, open_clip runs in huggingface_hub offline mode (cache
only), and when the weights are not cached either we raise one line that names the
flag and the setting that point to a local checkpoint instead.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import socket
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

import torch
from torch import nn

from ml.device import pick_device
from ml.errors import SeagrassError

DEFAULT_MODEL = "ViT-B-32"
DEFAULT_PRETRAINED = "openai"
CLI_FLAG = "--clip-pretrained PATH"
SERVICE_SETTING = "SEAGRASS_CLIP_PRETRAINED"
PROBE_TIMEOUT_S = 3.0
DEFAULT_HF_ENDPOINT = "https://huggingface.co"

_hub_lock = threading.Lock()


class ClipError(SeagrassError):
    """CLIP weights or architecture cannot be loaded."""


class ClipWeightsUnavailable(ClipError):
    """The weights of a pretrained tag can be neither downloaded nor found in the cache."""


@dataclass
class ClipModel:
    """An open_clip model with its evaluation preprocess and tokenizer."""

    model: nn.Module
    preprocess: Callable[[Any], torch.Tensor]
    tokenizer: Callable[[list[str]], torch.Tensor]
    model_name: str
    pretrained: str
    device: torch.device
    # Identifies the weights: the tag, or the SHA-256 of the local checkpoint file.
    weights_id: str

    @property
    def identity(self) -> str:
        """What pseudo-labels depend on besides the images and prompts."""
        return f"{self.model_name}:{self.weights_id}"

    @torch.no_grad()
    def encode_text(self, prompts: list[str]) -> torch.Tensor:
        """L2-normalised text features, (len(prompts), D), float32."""
        tokens = self.tokenizer(prompts).to(self.device)
        features = self.model.encode_text(tokens).float()  # type: ignore[operator]
        return torch.nn.functional.normalize(features, dim=-1)

    @torch.no_grad()
    def encode_images(self, images: torch.Tensor) -> torch.Tensor:
        """L2-normalised image features of preprocessed images (B, 3, H, W), float32."""
        features = self.model.encode_image(images.to(self.device)).float()  # type: ignore[operator]
        return torch.nn.functional.normalize(features, dim=-1)

    @property
    def logit_scale(self) -> float:
        scale = getattr(self.model, "logit_scale", None)
        if scale is None:
            return 100.0  # CLIP's trained temperature, for models that do not carry one
        return float(scale.detach().float().exp().clamp(max=100.0).item())


def load_clip(
    model_name: str = DEFAULT_MODEL,
    pretrained: str | Path = DEFAULT_PRETRAINED,
    *,
    device: str | torch.device | None = None,
    cache_dir: str | Path | None = None,
    quick_gelu: bool = False,
    probe_timeout_s: float = PROBE_TIMEOUT_S,
) -> ClipModel:
    """Load ``model_name`` with weights ``pretrained`` (open_clip tag or local file).

    ``model_name`` may also be a path to an open_clip model config JSON (an
    architecture open_clip does not ship); its file stem becomes the model name.
    ``quick_gelu`` forces QuickGELU, which OpenAI's weights need when they are given
    as a file to a plain ``ViT-B-32`` (a tag sets it by itself).
    """
    import open_clip

    name = _resolve_model_name(model_name)
    target = pick_device(str(device) if device is not None else None)
    source = str(pretrained)
    cache = str(cache_dir) if cache_dir is not None else None
    kwargs: dict[str, Any] = {"device": target, "force_quick_gelu": quick_gelu, "cache_dir": cache}
    tag_cfg = open_clip.get_pretrained_cfg(name, source) if not Path(source).is_file() else {}
    if Path(source).is_file():
        weights_id = "sha256:" + _sha256(Path(source))
        with _convert_errors(name, source):
            model, _, preprocess = open_clip.create_model_and_transforms(
                name, pretrained=source, **kwargs
            )
    elif tag_cfg:
        online = _hub_reachable(tag_cfg, probe_timeout_s)
        if not online and not _tag_cached(tag_cfg, cache):
            raise ClipWeightsUnavailable(_unavailable_message(name, source, "are not cached"))
        weights_id = source
        with _hub_offline(not online), _convert_errors(name, source):
            model, _, preprocess = open_clip.create_model_and_transforms(
                name, pretrained=source, **kwargs
            )
    else:
        looks_like_path = any(sep in source for sep in ("/", "\\")) or Path(source).suffix
        if looks_like_path:
            raise ClipError(f"CLIP checkpoint file not found: {source}")
        tags = open_clip.list_pretrained_tags_by_model(name)
        raise ClipError(
            f"unknown CLIP weights {source!r} for {name}: give a local checkpoint file or "
            f"a tag ({', '.join(tags[:6]) if tags else 'none exist for this model'})"
        )
    model.eval()
    tokenizer = open_clip.get_tokenizer(name)
    return ClipModel(
        model=model,
        preprocess=preprocess,
        tokenizer=tokenizer,
        model_name=name,
        pretrained=source,
        device=target,
        weights_id=weights_id,
    )


def weights_cached(
    model_name: str, pretrained: str | Path, cache_dir: str | Path | None = None
) -> bool:
    """Whether ``load_clip`` would find these weights without the network: a local file,
    or a tag already in open_clip's cache. Never touches the network."""
    import open_clip

    source = str(pretrained)
    if Path(source).is_file():
        return True
    tag_cfg = open_clip.get_pretrained_cfg(_resolve_model_name(model_name), source)
    return bool(tag_cfg) and _tag_cached(tag_cfg, str(cache_dir) if cache_dir else None)


def _resolve_model_name(model_name: str) -> str:
    import open_clip

    path = Path(model_name)
    if path.suffix == ".json":
        if not path.is_file():
            raise ClipError(f"CLIP model config not found: {path}")
        open_clip.add_model_config(path)
        return path.stem
    if open_clip.get_model_config(model_name) is None:
        raise ClipError(
            f"unknown CLIP architecture {model_name!r}: use an open_clip name such as "
            f"{DEFAULT_MODEL} or ViT-B-16, or give a model config .json file"
        )
    return model_name


@contextlib.contextmanager
def _convert_errors(name: str, source: str) -> Iterator[None]:
    """open_clip raises RuntimeError/FileNotFoundError; give the user one line instead."""
    try:
        yield
    except SeagrassError:
        raise
    except Exception as exc:  # open_clip and torch.load raise many types for bad files
        text = " ".join(str(exc).split())
        if "download" in text.lower() or "hub" in text.lower():
            raise ClipWeightsUnavailable(
                _unavailable_message(name, source, f"failed: {text[:200]}")
            ) from exc
        raise ClipError(f"cannot load CLIP {name} weights from {source}: {text[:300]}") from exc


def _unavailable_message(name: str, tag: str, reason: str) -> str:
    return (
        f"CLIP weights {name}/{tag} could not be downloaded (offline?) and {reason}; "
        f"point {CLI_FLAG} (CLI) or {SERVICE_SETTING} (service) to a local checkpoint file"
    )


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _env_offline() -> bool:
    value = os.environ.get("HF_HUB_OFFLINE") or os.environ.get("TRANSFORMERS_OFFLINE") or ""
    return value.strip().lower() in ("1", "on", "yes", "true")


def _tag_host(tag_cfg: dict[str, Any]) -> tuple[str, int]:
    """The host the tag's weights would come from (the hub, or the URL's host)."""
    from open_clip.pretrained import has_hf_hub

    if tag_cfg.get("hf_hub") and has_hf_hub():
        url = os.environ.get("HF_ENDPOINT") or DEFAULT_HF_ENDPOINT
    else:
        url = str(tag_cfg.get("url") or DEFAULT_HF_ENDPOINT)
    parsed = urlparse(url)
    port = parsed.port or (443 if parsed.scheme == "https" else 80)
    return parsed.hostname or "huggingface.co", port


def _hub_reachable(tag_cfg: dict[str, Any], timeout_s: float) -> bool:
    """Whether a TCP connection to the weights' host opens within ``timeout_s``.

    Name resolution has no timeout of its own, so the probe runs in a daemon thread.
    """
    if _env_offline():
        return False
    host, port = _tag_host(tag_cfg)
    result: list[bool] = []

    def probe() -> None:
        try:
            with socket.create_connection((host, port), timeout=timeout_s):
                result.append(True)
        except OSError:
            result.append(False)

    thread = threading.Thread(target=probe, name="clip-hub-probe", daemon=True)
    thread.start()
    thread.join(timeout_s + 0.5)
    return bool(result and result[0])


def _tag_cached(tag_cfg: dict[str, Any], cache_dir: str | None) -> bool:
    """Whether open_clip would find the tag's weights without the network."""
    if "file" in tag_cfg:
        return Path(tag_cfg["file"]).is_file()
    from open_clip.pretrained import has_hf_hub

    hub = str(tag_cfg.get("hf_hub") or "")
    if hub and has_hf_hub():
        from huggingface_hub import try_to_load_from_cache
        from open_clip.pretrained import HF_WEIGHTS_NAME, _get_safe_alternatives

        repo_id, filename = os.path.split(hub)
        filename = filename or HF_WEIGHTS_NAME
        for candidate in [*_get_safe_alternatives(filename), filename]:
            found = try_to_load_from_cache(repo_id, candidate, cache_dir=cache_dir)
            if isinstance(found, str) and Path(found).is_file():
                return True
        return False
    url = str(tag_cfg.get("url") or "")
    if url:
        root = cache_dir or os.path.expanduser("~/.cache/clip")
        return (Path(root) / os.path.basename(url)).is_file()
    return False


@contextlib.contextmanager
def _hub_offline(offline: bool) -> Iterator[None]:
    """Run huggingface_hub in offline mode (cache only, no retries) for the block.

    The hub reads HF_HUB_OFFLINE once at import, so the module constant is set for
    the duration and restored; a lock keeps concurrent loads from interleaving.
    """
    if not offline:
        yield
        return
    try:
        from huggingface_hub import constants
    except ImportError:
        yield
        return
    with _hub_lock:
        before = constants.HF_HUB_OFFLINE
        constants.HF_HUB_OFFLINE = True
        try:
            yield
        finally:
            constants.HF_HUB_OFFLINE = before
