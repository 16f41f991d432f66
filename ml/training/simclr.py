"""SimCLR pretext training of the encoder (ResNet-18 by default) on unlabeled grid patches.

Every image under the data folder (any layout) is split into the grid; every cell is
one unlabeled patch. Each step draws two augmented views of a batch of patches
(random resized crop, flips, colour jitter, blur: ``ml.augment.simclr_views``) and
minimises NT-Xent over the 2B views. The result is an encoder file that
``ml.models.create_model(encoder_weights=...)`` and SeaFeats' ``--init`` load.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ml.augment import simclr_views
from ml.bundle import atomic_torch_save
from ml.errors import TrainingError
from ml.imageio import find_images
from ml.losses import nt_xent
from ml.models import DEFAULT_BACKBONE, PatchClassifier
from ml.patches import load_grid_patches, load_many, normalize
from ml.training.checkpoint import checkpoint_path_for, run_epochs
from ml.training.config import SimCLRConfig, with_overrides
from ml.training.progress import ProgressCallback, Reporter
from ml.training.provenance import build_provenance
from ml.training.runtime import (
    autocast,
    grad_scaler,
    optimizer_step,
    place_model,
    resolve_device,
    seed_everything,
    torch_threads,
)
from ml.training.state import TrainState

ENCODER_FORMAT = "seagrass-encoder"
PROJECTION_DIM = 128


class SimCLRModel(nn.Module):
    """The classifier's encoder plus a projection head used only for the pretext."""

    def __init__(
        self, projection_dim: int = PROJECTION_DIM, backbone: str = DEFAULT_BACKBONE
    ) -> None:
        super().__init__()
        classifier = PatchClassifier(2, backbone=backbone)
        self.encoder = classifier.encoder
        width = classifier.feature_dim
        self.projector = nn.Sequential(
            nn.Linear(width, width),
            nn.ReLU(inplace=True),
            nn.Linear(width, projection_dim),
        )

    def forward(self, views: torch.Tensor) -> torch.Tensor:
        return self.projector(self.encoder(views).mean(dim=(2, 3)))


def load_unlabeled_patches(
    data_dir: str | Path,
    rows: int,
    cols: int,
    patch_size: int,
    reporter: Reporter | None = None,
) -> tuple[list[Path], torch.Tensor]:
    """All grid patches of every image under ``data_dir``: (N*rows*cols, 3, p, p) uint8."""
    root = Path(data_dir)
    if not root.is_dir():
        raise TrainingError(f"data folder not found: {root}")
    paths = find_images(root)
    if not paths:
        raise TrainingError(f"no images found under {root}")

    def on_image(done: int, total: int) -> None:
        if reporter is not None:
            reporter(
                epoch=0,
                epochs=1,
                step=0,
                steps=1,
                stage="load",
                message=f"loaded {done}/{total} images",
            )

    tensors = load_many(paths, lambda p: load_grid_patches(p, rows, cols, patch_size), on_image)
    return paths, torch.cat(tensors)


def train_simclr(
    data_dir: str | Path,
    *,
    out: str | Path,
    config: SimCLRConfig | None = None,
    device: str | None = None,
    progress: ProgressCallback | None = None,
    num_threads: int | None = None,
    resume: bool = False,
    **options: Any,
) -> dict[str, Any]:
    """Train the encoder contrastively and save it to ``out``; return the saved payload.

    ``config`` (:class:`SimCLRConfig`) holds the pretext's settings; keyword ``options``
    named like its fields override it. The encoder file holds ``{"format", "encoder":
    state dict, "meta": {...}}`` with the run's provenance in ``meta``. ``resume``
    continues an interrupted run from ``out``'s checkpoint (``out.ckpt``, removed once
    the encoder is saved).
    """
    config = with_overrides(SimCLRConfig, config, options)
    rows, cols, patch_size, epochs = config.rows, config.cols, config.patch_size, config.epochs
    batch_size, backbone = config.batch_size, config.backbone
    crop = config.crop_size or patch_size
    out = Path(out)
    run_device = resolve_device(device)
    reporter = Reporter(progress, "simclr")
    record = {
        "trainer": "simclr",
        **config.record(),
        "crop_size": crop,
        "projection_dim": PROJECTION_DIM,
    }
    with torch_threads(num_threads):
        seed_everything(config.seed)
        paths, patches = load_unlabeled_patches(data_dir, rows, cols, patch_size, reporter)
        if patches.shape[0] < 2:
            raise TrainingError("SimCLR needs at least 2 patches")
        steps = max(1, patches.shape[0] // batch_size)
        effective_batch = min(batch_size, patches.shape[0])
        model = place_model(SimCLRModel(backbone=backbone), run_device)
        optimizer = torch.optim.Adam(
            model.parameters(), lr=config.lr, weight_decay=config.weight_decay
        )
        scheduler = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=epochs)
        state = TrainState(model=model, optimizer=optimizer, scheduler=scheduler, config=record)
        scaler = grad_scaler(run_device)

        def run_epoch(epoch: int) -> dict[str, Any]:
            model.train()
            order = torch.randperm(patches.shape[0])
            total = 0.0
            for step in range(steps):
                index = order[step * effective_batch : (step + 1) * effective_batch]
                batch = patches[index].to(run_device).float() / 255.0
                jitter = config.colour_jitter
                views = torch.cat(
                    [simclr_views(batch, crop, jitter), simclr_views(batch, crop, jitter)]
                )
                with autocast(run_device):
                    z = model(normalize(views))
                z1, z2 = z.float().chunk(2)
                loss = nt_xent(z1, z2, temperature=config.temperature)
                optimizer_step(optimizer, scaler, loss)
                total += loss.item()
                reporter(epoch=epoch, epochs=epochs, step=step + 1, steps=steps, loss=loss.item())
            scheduler.step()
            return {"loss": total / steps, "lr": optimizer.param_groups[0]["lr"]}

        checkpoint = checkpoint_path_for(out)
        started = time.perf_counter()
        run_epochs(
            state,
            epochs=epochs,
            run_epoch=run_epoch,
            checkpoint=checkpoint,
            resume=resume,
            reporter=reporter,
        )
        provenance = build_provenance(
            trainer="simclr",
            hyperparameters=record,
            files=paths,
            root=data_dir,
            state=state,
            device=run_device,
            extra={
                "patches": int(patches.shape[0]),
                "session_wall_s": time.perf_counter() - started,
            },
        )
    payload = {
        "format": ENCODER_FORMAT,
        "encoder": {k: v.detach().cpu() for k, v in model.encoder.state_dict().items()},
        "meta": {
            "rows": rows,
            "cols": cols,
            "patch_size": patch_size,
            "backbone": backbone,
            "provenance": provenance,
        },
    }
    atomic_torch_save(payload, out)
    checkpoint.unlink(missing_ok=True)
    return payload
