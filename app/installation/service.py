"""TEMPORARY SHIM of the lead's installation service (issue 14 item 4), same signatures;
replaced by the real module at merge. Only what the Train chain needs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from app.config import Settings
from app.queue import get_queue_settings
from ml.errors import SeagrassError

HOW_TO_ADD_CLIP = (
    "Install CLIP weights with `seagrass weights import FILE` (a file carried in by hand) "
    "or `seagrass weights fetch` on a machine that is online."
)


class WeightsMissing(SeagrassError):
    """No usable weights of a kind are installed."""

    retryable = False  # running the job again cannot help until weights are added


@dataclass(frozen=True)
class WeightStatus:
    available: bool
    name: str
    path: Path | None
    reason: str | None
    how_to_add: str | None


def clip_weights(settings: Settings) -> WeightStatus:
    queue = get_queue_settings()
    source = Path(queue.clip_pretrained)
    if source.is_file():
        return WeightStatus(True, queue.clip_model, source, None, None)
    return WeightStatus(
        False,
        queue.clip_model,
        None,
        "No CLIP weights are installed on this machine, so SeaCLIP (which learns from "
        "CLIP's pseudo-labels) cannot be trained.",
        HOW_TO_ADD_CLIP,
    )


def clip_for_pseudo_labels(settings: Settings) -> tuple[str, str]:
    status = clip_weights(settings)
    if not status.available or status.path is None:
        raise WeightsMissing(f"{status.reason} {status.how_to_add}")
    return status.name, str(status.path)
