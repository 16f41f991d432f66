"""The tiny CLIP checkpoint of the worker tests, for the end-to-end loop, and a queue
that records what the retraining trigger would send to the broker."""

from __future__ import annotations

from typing import Any

import pytest

from app.flows import retrain_trigger
from tests.app.conftest import Api
from tests.worker.conftest import tiny_clip

__all__ = ["FakeQueue", "queue", "tiny_clip"]


class FakeQueue:
    """Records what would be sent to the broker."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, dict[str, Any]]] = []

    def send(self, task_name: str, kwargs: dict[str, Any], task_id: str) -> str:
        self.sent.append((task_name, kwargs))
        return task_id


@pytest.fixture
def queue(api: Api, monkeypatch: pytest.MonkeyPatch) -> FakeQueue:
    fake = FakeQueue()
    api.app.state.queue = fake  # the policy endpoint's queue
    monkeypatch.setattr(retrain_trigger, "default_queue", lambda settings: fake)  # the label hooks'
    return fake
