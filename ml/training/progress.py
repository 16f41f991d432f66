"""Progress reports and cancellation: what a trainer tells its caller while it runs.

A trainer is a library function that takes a ``progress`` callback. The callback gets
a :class:`Progress` after every batch and every epoch; it may raise
:class:`ml.errors.TrainingCancelled` to stop the run within one batch (the workers use
this for job cancellation).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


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
