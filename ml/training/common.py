"""What every trainer shares: progress, cancellation, seeding, precision, checkpoints,
resumption and the provenance a bundle records about its run.

A trainer is a library function that takes a ``progress`` callback. The callback gets
a :class:`Progress` after every batch and every epoch; it may raise
:class:`TrainingCancelled` to stop the run within one batch (the workers use this for
job cancellation). The epoch loop is :func:`run_epochs`: it checkpoints atomically
after every epoch and, on ``resume``, continues an interrupted run from its last
complete epoch to the same epoch count.
"""

from __future__ import annotations

import contextlib
import hashlib
import math
import platform
import random
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch
from torch import nn

from ml.bundle import atomic_torch_save, file_sha256, load_bundle
from ml.device import autocast_dtype, pick_device
from ml.errors import BundleError, SeagrassError
from ml.models import IMAGENET, PatchClassifier, create_model, load_encoder_weights

CHECKPOINT_FORMAT = "seagrass-train-checkpoint"
CHECKPOINT_VERSION = 1


class TrainingError(SeagrassError):
    """Training cannot start or go on (bad data, bad settings, unusable checkpoint)."""


class TrainingCancelled(SeagrassError):
    """Raised by a progress callback to stop training; the last checkpoint stays valid."""


@dataclass
class Progress:
    """One progress report. ``fraction`` runs from 0 to 1 over the whole run."""

    stage: str
    epoch: int
    epochs: int
    step: int
    steps: int
    fraction: float
    loss: float | None = None
    message: str = ""
    metrics: dict[str, Any] = field(default_factory=dict)


ProgressCallback = Callable[[Progress], None]


class Reporter:
    """Sends :class:`Progress` reports for one stage to an optional callback."""

    def __init__(self, callback: ProgressCallback | None, stage: str) -> None:
        self.callback = callback
        self.stage = stage

    def __call__(
        self,
        *,
        epoch: int,
        epochs: int,
        step: int,
        steps: int,
        loss: float | None = None,
        message: str = "",
        metrics: dict[str, Any] | None = None,
        stage: str | None = None,
    ) -> None:
        if self.callback is None:
            return
        fraction = overall_fraction(epoch, epochs, step, steps)
        self.callback(
            Progress(
                stage=stage or self.stage,
                epoch=epoch,
                epochs=epochs,
                step=step,
                steps=steps,
                fraction=fraction,
                loss=loss,
                message=message,
                metrics=dict(metrics or {}),
            )
        )


def overall_fraction(epoch: int, epochs: int, step: int, steps: int) -> float:
    """Fraction of the run done when ``step`` of ``steps`` in 0-based ``epoch`` is done."""
    if epochs <= 0:
        return 1.0
    within = step / steps if steps > 0 else 1.0
    return float(min(1.0, max(0.0, (epoch + within) / epochs)))


# ----------------------------------------------------------------------- devices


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


# A validation set: a folder of images and the cells CSV that labels them.
Validation = tuple[str | Path, str | Path]


def validation_files(validation: Validation | None) -> tuple[Path, Path] | None:
    """``validation`` as (images folder, cells CSV) paths; None: no validation."""
    if validation is None:
        return None
    if isinstance(validation, str | Path) or len(validation) != 2:
        raise TrainingError(f"validation is (images folder, cells CSV), got {validation!r}")
    images, labels = validation
    return Path(images), Path(labels)


# ----------------------------------------------------------------------- seeding


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch, so CPU runs repeat exactly."""
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)
    if torch.cuda.is_available():
        torch.cuda.manual_seed_all(seed)


def rng_state() -> dict[str, Any]:
    """The random state of python, numpy and torch, storable with weights_only."""
    version, mt, gauss = random.getstate()
    np_state: Any = np.random.get_state()
    state: dict[str, Any] = {
        "python": [version, list(mt), gauss],
        "numpy": [
            str(np_state[0]),
            torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
            int(np_state[2]),
            int(np_state[3]),
            float(np_state[4]),
        ],
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    version, mt, gauss = state["python"]
    random.setstate((int(version), tuple(int(x) for x in mt), gauss))
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state(
        (str(name), keys.numpy().astype(np.uint32), int(pos), int(has_gauss), float(cached))
    )
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# ----------------------------------------------------------------------- checkpoints


def checkpoint_path_for(out: str | Path) -> Path:
    """Where the training checkpoint of a run writing ``out`` lives (beside it)."""
    out = Path(out)
    return out.with_name(out.name + ".ckpt")


@dataclass
class TrainState:
    """Everything a checkpoint restores. ``epoch`` counts completed epochs."""

    model: nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: Any = None
    epoch: int = 0
    history: list[dict[str, Any]] = field(default_factory=list)
    config: dict[str, Any] = field(default_factory=dict)
    # Trainer-specific tensors or plain data to carry across a resume.
    extra: dict[str, Any] = field(default_factory=dict)
    # Wall time of earlier sessions of a resumed run.
    elapsed_s: float = 0.0


def save_checkpoint(path: str | Path, state: TrainState) -> None:
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "epoch": state.epoch,
        "model": {k: v.detach().cpu() for k, v in state.model.state_dict().items()},
        "optimizer": state.optimizer.state_dict(),
        "scheduler": state.scheduler.state_dict() if state.scheduler is not None else None,
        "history": json_safe(state.history),
        "config": json_safe(state.config),
        "extra": state.extra,
        "elapsed_s": state.elapsed_s,
        "rng": rng_state(),
    }
    atomic_torch_save(payload, path)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Read a training checkpoint (weights_only: never executes code from the file)."""
    path = Path(path)
    if not path.is_file():
        raise TrainingError(f"no training checkpoint to resume at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt files
        raise TrainingError(f"{path} is not a readable training checkpoint: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise TrainingError(f"{path} is not a seagrass training checkpoint")
    return payload


# Settings that may differ between an interrupted run and its resumption.
RESUMABLE_DIFFERENCES = frozenset({"device", "resume", "out", "num_threads"})


def restore_checkpoint(path: str | Path, state: TrainState) -> None:
    """Load a checkpoint into ``state``; refuse one written with other settings."""
    payload = load_checkpoint(path)
    saved = payload.get("config") or {}
    current = json_safe(state.config)
    changed = sorted(
        key
        for key in set(saved) | set(current)
        if key not in RESUMABLE_DIFFERENCES and saved.get(key) != current.get(key)
    )
    if changed:
        raise TrainingError(
            f"cannot resume from {path}: it was written with other settings "
            f"({', '.join(changed)}); rerun with the same settings or with resume=False"
        )
    try:
        state.model.load_state_dict(payload["model"])
        state.optimizer.load_state_dict(payload["optimizer"])
        if state.scheduler is not None and payload.get("scheduler") is not None:
            state.scheduler.load_state_dict(payload["scheduler"])
    except (KeyError, RuntimeError, ValueError) as exc:
        raise TrainingError(f"checkpoint {path} does not fit this model: {exc}") from exc
    state.epoch = int(payload["epoch"])
    state.history = list(payload.get("history") or [])
    state.extra = dict(payload.get("extra") or {})
    state.elapsed_s = float(payload.get("elapsed_s") or 0.0)
    set_rng_state(payload["rng"])


EpochFn = Callable[[int], dict[str, Any]]


def run_epochs(
    state: TrainState,
    *,
    epochs: int,
    run_epoch: EpochFn,
    checkpoint: str | Path | None,
    resume: bool = False,
    reporter: Reporter | None = None,
) -> TrainState:
    """Run epochs ``state.epoch .. epochs-1``, checkpointing after each one.

    ``run_epoch(epoch)`` trains one epoch and returns its record (``loss`` and any
    validation metrics, JSON-safe); it is appended to ``state.history``. With
    ``resume`` and an existing checkpoint, training continues where it stopped.
    """
    if epochs < 1:
        raise TrainingError(f"epochs must be at least 1, got {epochs}")
    if resume:
        if checkpoint is None:
            raise TrainingError("resume needs a checkpoint path")
        if Path(checkpoint).is_file():
            restore_checkpoint(checkpoint, state)
            if reporter is not None:
                reporter(
                    epoch=state.epoch,
                    epochs=epochs,
                    step=0,
                    steps=1,
                    message=f"resumed after epoch {state.epoch} from {checkpoint}",
                )
        else:
            raise TrainingError(f"resume=True but there is no checkpoint at {checkpoint}")
    if state.epoch > epochs:
        raise TrainingError(
            f"the checkpoint has already run {state.epoch} epochs, more than epochs={epochs}"
        )
    while state.epoch < epochs:
        started = time.perf_counter()
        record = dict(run_epoch(state.epoch))
        record.setdefault("epoch", state.epoch + 1)
        record["wall_s"] = round(time.perf_counter() - started, 3)
        state.elapsed_s += record["wall_s"]
        state.history.append(json_safe(record))
        state.epoch += 1
        if checkpoint is not None:
            save_checkpoint(checkpoint, state)
        if reporter is not None:
            loss = record.get("loss")
            reporter(
                epoch=state.epoch - 1,
                epochs=epochs,
                step=1,
                steps=1,
                loss=float(loss) if isinstance(loss, int | float) else None,
                message=f"epoch {state.epoch}/{epochs} done",
                metrics={k: v for k, v in record.items() if k != "loss"},
            )
    return state


# ----------------------------------------------------------------------- provenance


def json_safe(value: Any) -> Any:
    """A copy of ``value`` made of JSON types only (tensors and paths become plain data)."""
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, str):
        return str(value)  # plain str: subclasses such as TorchVersion do not unpickle safely
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, torch.Tensor):
        return json_safe(value.detach().cpu().tolist())
    if isinstance(value, np.generic):
        return json_safe(value.item())
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [json_safe(v) for v in value]
    if isinstance(value, torch.device | torch.dtype):
        return str(value)
    return repr(value)


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def data_fingerprint(files: Iterable[str | Path], root: str | Path | None = None) -> str:
    """SHA-256 over sorted (relative path, size, file SHA-256) of the training files."""
    base = Path(root) if root is not None else None
    entries = []
    for raw in files:
        path = Path(raw)
        try:
            name = path.relative_to(base).as_posix() if base is not None else path.as_posix()
        except ValueError:  # a file outside the data folder (e.g. a labels CSV)
            name = f"<external>/{path.name}"
        entries.append((name, path.stat().st_size, _file_sha256(path)))
    digest = hashlib.sha256()
    for name, size, sha in sorted(entries):
        digest.update(f"{name}\0{size}\0{sha}\n".encode())
    return digest.hexdigest()


def library_versions() -> dict[str, str]:
    import torchvision

    return {
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torchvision": torchvision.__version__,
        "numpy": np.__version__,
    }


def device_description(device: torch.device) -> str:
    if device.type == "cuda":
        return f"{device} ({torch.cuda.get_device_name(device)})"
    precision = "bf16" if autocast_dtype(device) is not None else "fp32"
    return f"cpu ({torch.get_num_threads()} threads, {precision})"


def build_provenance(
    *,
    trainer: str,
    hyperparameters: dict[str, Any],
    files: Sequence[str | Path],
    root: str | Path | None,
    state: TrainState,
    device: torch.device,
    warnings: Sequence[str] = (),
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The JSON-safe record of a run that goes into ``bundle.meta.provenance``."""
    provenance: dict[str, Any] = {
        "trained": True,
        "trainer": trainer,
        "data": {
            "root": str(root) if root is not None else None,
            "files": len(files),
            "fingerprint": data_fingerprint(files, root),
        },
        "hyperparameters": hyperparameters,
        "epochs_run": state.epoch,
        "history": state.history,
        "wall_time_s": round(state.elapsed_s, 3),
        "device": device_description(device),
        "versions": library_versions(),
        "command": " ".join(sys.argv[:1]),
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "warnings": list(warnings),
    }
    if extra:
        provenance.update(extra)
    return json_safe(provenance)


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


def tqdm_progress(desc: str) -> Any:
    """A context manager yielding a ProgressCallback that drives a tqdm bar on stderr."""
    return _TqdmProgress(desc)


class _TqdmProgress:
    def __init__(self, desc: str) -> None:
        self.desc = desc
        self.bar: Any = None

    def __enter__(self) -> ProgressCallback:
        from tqdm import tqdm

        self.bar = tqdm(total=1000, desc=self.desc, file=sys.stderr, unit="‰", leave=True)
        return self._update

    def _update(self, progress: Progress) -> None:
        target = round(progress.fraction * 1000)
        if target > self.bar.n:
            self.bar.update(target - self.bar.n)
        postfix = {"stage": progress.stage, "epoch": f"{progress.epoch + 1}/{progress.epochs}"}
        if progress.loss is not None:
            postfix["loss"] = f"{progress.loss:.4f}"
        self.bar.set_postfix(postfix, refresh=False)
        if progress.message and progress.message.startswith("warning"):
            self.bar.write(progress.message, file=sys.stderr)

    def __exit__(self, *exc: object) -> None:
        self.bar.close()


# ----------------------------------------------------------------------- initial model


def initial_model(
    init: str | Path, classes: Sequence[str], backbone: str
) -> tuple[PatchClassifier, dict[str, Any]]:
    """The starting model for ``init`` and a record of where it came from.

    ``init``: "random" or "imagenet" (the backbone's packaged ImageNet weights), a
    seagrass bundle (all weights; only the encoder when its classes differ) or an
    encoder file (an ImageNet state dict or a SimCLR encoder). A bundle brings its own
    backbone; ``backbone`` applies to everything else.
    """
    if str(init) in ("random", IMAGENET):
        try:
            model = create_model(
                len(classes), backbone=backbone, encoder_weights=None if init == "random" else init
            )
        except BundleError as exc:
            raise TrainingError(f"init {init!r}: {exc}") from exc
        return model, {"init": str(init), "backbone": backbone}
    path = Path(init)
    if not path.is_file():
        raise TrainingError(
            f"init must be 'random', 'imagenet', an encoder file or a bundle; not found: {path}"
        )
    info: dict[str, Any] = {"init": str(path), "init_sha256": file_sha256(path)}
    try:
        bundle = load_bundle(path)
    except BundleError:
        bundle = None
    if bundle is not None:
        model = create_model(len(classes), backbone=bundle.meta.backbone)
        if bundle.meta.classes == list(classes):
            model.load_state_dict(bundle.model.state_dict())
            info["init_kind"] = f"bundle:{bundle.meta.kind}"
        else:
            model.encoder.load_state_dict(bundle.model.encoder.state_dict())
            info["init_kind"] = f"bundle-encoder:{bundle.meta.kind}"
        info["backbone"] = model.backbone
        return model, info
    model = create_model(len(classes), backbone=backbone)
    try:
        load_encoder_weights(model, path)
    except BundleError as exc:
        raise TrainingError(
            f"init {str(path)!r} is not a readable encoder or bundle for {backbone}: "
            f"{str(exc).splitlines()[0]}"
        ) from exc
    info.update(init_kind="encoder", backbone=backbone)
    return model, info


# ----------------------------------------------------------------------- class weights

# The paper's class weights for [Background, Ferny, Rounded, Strappy].
DEFAULT_CLASSES = ("Background", "Ferny", "Rounded", "Strappy")
DEFAULT_CLASS_WEIGHTS = (1.0, 1.5, 1.2, 1.2)


def default_class_weights(classes: Sequence[str]) -> list[float]:
    """The paper's weights for its four classes; 1.0 background and 1.2 otherwise."""
    if tuple(classes) == DEFAULT_CLASSES:
        return list(DEFAULT_CLASS_WEIGHTS)
    return [1.0] + [1.2] * (len(classes) - 1)


def parse_class_weights(text: str | Sequence[float] | None, classes: Sequence[str]) -> list[float]:
    """``"1.0,1.5,1.2,1.2"`` (or a list) checked against the class list; None = default."""
    if text is None:
        return default_class_weights(classes)
    if isinstance(text, str):
        try:
            weights = [float(part) for part in text.split(",") if part.strip()]
        except ValueError as exc:
            raise TrainingError(f"class weights must be comma-separated numbers: {text!r}") from exc
    else:
        weights = [float(w) for w in text]
    if len(weights) != len(classes):
        raise TrainingError(
            f"{len(weights)} class weights given for {len(classes)} classes {list(classes)}"
        )
    if any(not math.isfinite(w) or w <= 0 for w in weights):
        raise TrainingError(f"class weights must be positive numbers: {weights}")
    return weights
