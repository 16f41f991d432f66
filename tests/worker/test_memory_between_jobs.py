"""A worker child hands freed memory back after every job it runs."""

from __future__ import annotations

import pytest
from celery import signals

import worker.celery_app as celery_app


def test_freed_memory_goes_back_after_each_job(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[bool] = []
    monkeypatch.setattr(celery_app, "give_back_freed_memory", lambda: calls.append(True) or True)
    # What Celery sends in the child once a task has returned or failed.
    signals.task_postrun.send(sender=None, task_id="t1", task=None, state="SUCCESS")
    signals.task_postrun.send(sender=None, task_id="t2", task=None, state="FAILURE")
    assert calls == [True, True]
