"""The shared training machinery: progress, seeding, checkpoints, resume, provenance."""

from __future__ import annotations

import json
import random
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from torch import nn

from ml.bundle import atomic_torch_save
from ml.classes import parse_class_weights
from ml.errors import CheckpointMismatch, TrainingCancelled, TrainingError
from ml.patches import grid_patch_tensor, normalize, whole_image_tensor
from ml.training.checkpoint import (
    checkpoint_path_for,
    load_checkpoint,
    rng_state,
    run_epochs,
    set_rng_state,
)
from ml.training.progress import Progress, Reporter, overall_fraction
from ml.training.provenance import build_provenance, data_fingerprint, json_safe
from ml.training.runtime import resolve_device, seed_everything
from ml.training.state import TrainState


def _state(seed: int = 0) -> TrainState:
    torch.manual_seed(seed)
    model = nn.Linear(3, 2)
    optimizer = torch.optim.Adam(model.parameters(), lr=0.1)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=1, gamma=0.5)
    return TrainState(model=model, optimizer=optimizer, scheduler=scheduler, config={"lr": 0.1})


def _epoch_fn(state: TrainState, reporter: Reporter, epochs: int) -> Any:
    def run(epoch: int) -> dict[str, Any]:
        losses = []
        for step in range(3):
            x = torch.randn(4, 3)
            loss = state.model(x).pow(2).mean()
            state.optimizer.zero_grad()
            loss.backward()
            state.optimizer.step()
            losses.append(loss.item())
            reporter(epoch=epoch, epochs=epochs, step=step + 1, steps=3, loss=loss.item())
        state.scheduler.step()
        return {"loss": sum(losses) / len(losses)}

    return run


def test_fraction_runs_from_zero_to_one() -> None:
    assert overall_fraction(0, 4, 0, 10) == 0.0
    assert overall_fraction(1, 4, 5, 10) == pytest.approx(0.375)
    assert overall_fraction(3, 4, 10, 10) == 1.0


def test_seeding_repeats_python_numpy_and_torch() -> None:
    seed_everything(7)
    first = (random.random(), np.random.rand(), torch.rand(1).item())
    seed_everything(7)
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == first


def test_rng_state_round_trips_through_a_weights_only_file(tmp_path: Path) -> None:
    seed_everything(3)
    atomic_torch_save({"rng": rng_state()}, tmp_path / "r.pt")
    expected = (random.random(), np.random.rand(), torch.rand(1).item())
    set_rng_state(torch.load(tmp_path / "r.pt", weights_only=True)["rng"])
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == expected


def test_interrupted_run_resumes_to_the_same_result(tmp_path: Path) -> None:
    epochs = 4
    seed_everything(0)
    reference = _state()
    run_epochs(
        reference,
        epochs=epochs,
        run_epoch=_epoch_fn(reference, Reporter(None, "t"), epochs),
        checkpoint=tmp_path / "ref.ckpt",
    )

    ckpt = tmp_path / "run.ckpt"

    def cancel_in_epoch_two(progress: Progress) -> None:
        if progress.epoch == 1 and progress.step == 2:
            raise TrainingCancelled("stop")

    seed_everything(0)
    first = _state()
    with pytest.raises(TrainingCancelled):
        run_epochs(
            first,
            epochs=epochs,
            run_epoch=_epoch_fn(first, Reporter(cancel_in_epoch_two, "t"), epochs),
            checkpoint=ckpt,
        )
    assert load_checkpoint(ckpt)["epoch"] == 1

    seed_everything(123)  # the checkpoint's RNG state must win over the fresh seed
    second = _state(seed=99)
    run_epochs(
        second,
        epochs=epochs,
        run_epoch=_epoch_fn(second, Reporter(None, "t"), epochs),
        checkpoint=ckpt,
        resume=True,
    )
    assert second.epoch == reference.epoch == epochs
    assert len(second.history) == epochs
    # What the resumed session itself did: it went on after epoch 1, ran the other 3.
    assert (second.resumed_after, second.session_epochs) == (1, epochs - 1)
    assert (reference.resumed_after, reference.session_epochs) == (None, epochs)
    for key, value in reference.model.state_dict().items():
        assert torch.allclose(value, second.model.state_dict()[key])
    assert [h["loss"] for h in second.history] == pytest.approx(
        [h["loss"] for h in reference.history]
    )


def test_resume_refuses_other_settings_and_missing_checkpoint(tmp_path: Path) -> None:
    state = _state()
    run_epochs(
        state,
        epochs=1,
        run_epoch=_epoch_fn(state, Reporter(None, "t"), 1),
        checkpoint=tmp_path / "c.ckpt",
    )
    other = _state()
    other.config = {"lr": 0.5}
    with pytest.raises(CheckpointMismatch, match="other settings"):
        run_epochs(
            other, epochs=2, run_epoch=lambda e: {}, checkpoint=tmp_path / "c.ckpt", resume=True
        )
    with pytest.raises(TrainingError, match="no checkpoint"):
        run_epochs(
            _state(),
            epochs=2,
            run_epoch=lambda e: {},
            checkpoint=tmp_path / "none.ckpt",
            resume=True,
        )


def test_corrupt_checkpoint_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.ckpt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(TrainingError, match="not a readable training checkpoint"):
        load_checkpoint(bad)


def test_checkpoint_is_always_loadable_while_being_rewritten(tmp_path: Path) -> None:
    path = tmp_path / "c.ckpt"
    atomic_torch_save(
        {"format": "seagrass-train-checkpoint", "n": 0, "w": torch.zeros(200_000)}, path
    )
    stop = threading.Event()
    failures: list[str] = []

    def reader() -> None:
        while not stop.is_set():
            try:
                payload = load_checkpoint(path)
                assert payload["w"].numel() == 200_000
            except Exception as exc:  # any failure means a half-written file was seen
                failures.append(repr(exc))

    thread = threading.Thread(target=reader)
    thread.start()
    try:
        for n in range(1, 15):
            atomic_torch_save(
                {"format": "seagrass-train-checkpoint", "n": n, "w": torch.full((200_000,), n)},
                path,
            )
    finally:
        stop.set()
        thread.join()
    assert not failures
    assert not list(tmp_path.glob("*.tmp"))


def test_fingerprint_depends_on_content_and_names(tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x.png").write_bytes(b"1")
    (tmp_path / "y.png").write_bytes(b"22")
    files = [tmp_path / "y.png", tmp_path / "a" / "x.png"]
    first = data_fingerprint(files, tmp_path)
    assert first == data_fingerprint(list(reversed(files)), tmp_path)
    (tmp_path / "y.png").write_bytes(b"23")
    assert data_fingerprint(files, tmp_path) != first


def test_provenance_is_json_safe(tmp_path: Path) -> None:
    (tmp_path / "x.png").write_bytes(b"1")
    state = _state()
    state.history = [{"loss": torch.tensor(0.5), "f1": np.float32(0.25), "nan": float("nan")}]
    prov = build_provenance(
        trainer="t",
        hyperparameters={"out": tmp_path / "m.pt"},
        files=[tmp_path / "x.png"],
        root=tmp_path,
        state=state,
        device=torch.device("cpu"),
    )
    text = json.dumps(prov, allow_nan=False)
    assert "torch" in prov["versions"] and prov["data"]["files"] == 1
    assert json.loads(text)["history"][0]["nan"] is None
    assert json_safe((1, Path("a"))) == [1, "a"]


def test_class_weights_parsing() -> None:
    four = ["Background", "Ferny", "Rounded", "Strappy"]
    assert parse_class_weights(None, four) == [1.0, 1.5, 1.2, 1.2]
    assert parse_class_weights(None, ["Background", "Seagrass", "Fish"]) == [1.0, 1.2, 1.2]
    assert parse_class_weights("1,2", ["a", "b"]) == [1.0, 2.0]
    with pytest.raises(TrainingError, match="3 class weights given for 4 classes"):
        parse_class_weights("1,2,3", four)
    with pytest.raises(TrainingError, match="numbers"):
        parse_class_weights("1,x", ["a", "b"])
    with pytest.raises(TrainingError, match="positive"):
        parse_class_weights("1,-2", ["a", "b"])


def test_device_errors_are_clear() -> None:
    assert resolve_device("cpu").type == "cpu"
    with pytest.raises(TrainingError):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(TrainingError, match="CUDA is not available"):
            resolve_device("cuda")


def test_patch_layouts() -> None:
    from PIL import Image

    image = Image.new("RGB", (90, 50), (255, 0, 0))
    image.paste((0, 0, 255), (45, 0, 90, 50))
    whole = whole_image_tensor(image, 2, 2, 32)
    assert whole.shape == (3, 64, 64) and whole.dtype == torch.uint8
    patches = grid_patch_tensor(image, 2, 2, 32)
    assert patches.shape == (4, 3, 32, 32)
    assert patches[0, 0].float().mean() == 255 and patches[1, 2].float().mean() == 255
    assert checkpoint_path_for(Path("/x/m.pt")) == Path("/x/m.pt.ckpt")
    normed = normalize(patches)
    assert normed.dtype == torch.float32 and normed.shape == patches.shape
