"""Model weights installed under ``<data_dir>/weights/<kind>/``: import, fetch, list.

Each kind holds one installed file and ``installed.json`` saying what it is. A file is
copied in under a temporary name, checked by loading it the way the service will, and
only then named in the manifest (written by an atomic rename), so a bad or interrupted
install leaves the previous one in place.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
import secrets
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torchvision.models import resnet18

from app.installation.catalog import WeightKind, WeightSpec
from app.installation.download import Progress, download
from ml.clip.loader import load_clip
from ml.errors import SeagrassError

MANIFEST = "installed.json"
CHUNK = 1 << 20


class WeightsError(SeagrassError):
    """Weights cannot be installed or read; the message says why in plain words."""


@dataclass(frozen=True)
class InstalledWeights:
    kind: str
    title: str
    file: str
    sha256: str
    size: int
    source: str
    installed_at: str
    # CLIP only: the open_clip architecture, a name or a config file beside the weights.
    clip_model: str = ""
    clip_model_config: str = ""

    def path(self, weights_dir: Path) -> Path:
        return weights_dir / self.kind / self.file

    def clip_model_arg(self, weights_dir: Path) -> str:
        """What ``ml.clip.loader.load_clip`` takes as the model: name or config path."""
        if self.clip_model_config:
            return str(weights_dir / self.kind / self.clip_model_config)
        return self.clip_model


def installed(weights_dir: Path, kind: WeightKind) -> InstalledWeights | None:
    """The installed weights of ``kind``, or None (also when the file has gone)."""
    manifest = weights_dir / kind.value / MANIFEST
    try:
        entry = InstalledWeights(**json.loads(manifest.read_text()))
    except FileNotFoundError:
        return None
    except (OSError, ValueError, TypeError) as exc:
        raise WeightsError(f"{manifest} is unreadable ({exc}); install the weights again") from exc
    return entry if entry.path(weights_dir).is_file() else None


def check_loads(kind: WeightKind, path: Path, clip_model: str) -> None:
    """Load the file the way training will; WeightsError if it is not such weights."""
    try:
        if kind is WeightKind.clip:
            clip = load_clip(clip_model, path, device="cpu")
            clip.encode_text(["a photo of seagrass"])
        else:
            state = torch.load(path, map_location="cpu", weights_only=True)
            if not isinstance(state, dict):
                raise WeightsError(f"{path.name} holds no state dict")
            resnet18(weights=None).load_state_dict(state, strict=True)
    except WeightsError:
        raise
    except Exception as exc:  # torch and open_clip raise many types for a wrong file
        text = " ".join(str(exc).split())[:300]
        raise WeightsError(f"{path.name} is not usable {kind.value} weights: {text}") from exc


def _copy_hashing(source: Path, target: Path) -> tuple[str, int]:
    digest = hashlib.sha256()
    size = 0
    with open(source, "rb") as src, open(target, "wb") as out:
        for block in iter(lambda: src.read(CHUNK), b""):
            digest.update(block)
            out.write(block)
            size += len(block)
        out.flush()
        os.fsync(out.fileno())
    return digest.hexdigest(), size


def _write_manifest(folder: Path, entry: InstalledWeights) -> None:
    temp = folder / f".{MANIFEST}.{secrets.token_hex(4)}"
    temp.write_text(json.dumps(asdict(entry), indent=2) + "\n")
    temp.replace(folder / MANIFEST)


def install_file(
    weights_dir: Path,
    kind: WeightKind,
    source: Path,
    *,
    title: str,
    origin: str,
    clip_model: str = "",
    clip_model_config: Path | None = None,
    move: bool = False,
) -> InstalledWeights:
    """Install ``source`` as the ``kind`` weights after checking that it loads."""
    if not source.is_file():
        raise WeightsError(f"no such file: {source}")
    if clip_model_config is not None and not clip_model_config.is_file():
        raise WeightsError(f"no such model config file: {clip_model_config}")
    folder = weights_dir / kind.value
    folder.mkdir(parents=True, exist_ok=True)
    incoming = folder / f".incoming-{secrets.token_hex(4)}"
    config_name = ""
    try:
        if move:
            source.replace(incoming)
            digest = hashlib.sha256()
            with open(incoming, "rb") as handle:
                for block in iter(lambda: handle.read(CHUNK), b""):
                    digest.update(block)
            sha256, size = digest.hexdigest(), incoming.stat().st_size
        else:
            sha256, size = _copy_hashing(source, incoming)
        model_arg = clip_model
        if clip_model_config is not None:
            # open_clip names a config's architecture after its file stem.
            config_name = clip_model_config.name
            shutil.copyfile(clip_model_config, folder / config_name)
            model_arg = str(folder / config_name)
        check_loads(kind, incoming, model_arg)
        final_name = f"{sha256[:12]}-{source.name}"
        previous = installed(weights_dir, kind)
        incoming.replace(folder / final_name)
        entry = InstalledWeights(
            kind=kind.value,
            title=title,
            file=final_name,
            sha256=sha256,
            size=size,
            source=origin,
            installed_at=dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
            clip_model=clip_model
            if clip_model_config is None
            else config_name.removesuffix(".json"),
            clip_model_config=config_name,
        )
        _write_manifest(folder, entry)
        if previous is not None and previous.file != final_name:
            previous.path(weights_dir).unlink(missing_ok=True)
        return entry
    finally:
        incoming.unlink(missing_ok=True)


def fetch(
    weights_dir: Path, spec: WeightSpec, progress: Progress | None = None
) -> InstalledWeights:
    """Download ``spec`` (resuming a partial download), verify, check and install it."""
    folder = weights_dir / spec.kind.value
    partial = folder / f".partial-{spec.filename}"
    download(spec.url, partial, spec.sha256, progress)
    named = folder / f".fetched-{secrets.token_hex(4)}" / spec.filename
    named.parent.mkdir(parents=True)
    try:
        partial.replace(named)
        return install_file(
            weights_dir,
            spec.kind,
            named,
            title=spec.title,
            origin=f"fetched from {spec.url}",
            clip_model=spec.clip_model,
            move=True,
        )
    finally:
        named.unlink(missing_ok=True)
        named.parent.rmdir()


def progress_printer(label: str) -> tuple[Progress, Callable[[], None]]:
    """A tqdm bar for downloads on the terminal: (update callback, close)."""
    from tqdm import tqdm

    bar = tqdm(desc=label, unit="B", unit_scale=True, unit_divisor=1024, leave=True)

    def update(done: int, total: int | None) -> None:
        if total is not None and bar.total != total:
            bar.total = total
        bar.n = done
        bar.refresh()

    return update, bar.close
