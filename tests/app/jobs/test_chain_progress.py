"""A Train chain's progress is its steps' progress, in the chain's own row (what the API
and the Jobs screen show), and its plan says a step runs while it runs: in process, with
stand-in steps that report half-way."""

from __future__ import annotations

from typing import Any

import pytest
from sqlalchemy.orm import Session, sessionmaker

from app.config import Settings
from app.flows import recipe
from app.jobs import runner
from app.jobs.models import Job
from app.projects.models import DEFAULT_CLASSES, Project

SETTINGS = Settings(job_heartbeat_s=0.05, clip_pretrained="/nonexistent/clip-weights.pt")


def test_the_chain_moves_with_its_running_step_and_names_it_running(
    factory: sessionmaker[Session], monkeypatch: pytest.MonkeyPatch
) -> None:
    with factory() as session:
        project = Project(name="p", classes=list(DEFAULT_CLASSES), prompts={})
        session.add(project)
        session.flush()
        chain = Job(project_id=project.id, kind="train", inputs={})
        session.add(chain)
        session.commit()
        chain_id = chain.id
    # Every report reaches the database, so each half-way report is seen at once.
    monkeypatch.setattr(runner, "PROGRESS_WRITE_INTERVAL_S", 0.0)
    seen: list[tuple[int, float, list[dict[str, Any]]]] = []

    def half_way(session: Session, job: Job, handle: runner.JobHandle) -> dict[str, Any]:
        handle.report(0.2, "training", "epoch 1 of 2")
        handle.report(0.5, "training", "epoch 2 of 2")
        with factory() as look:
            row = look.get(Job, chain_id)
            assert row is not None and row.result is not None
            seen.append((job.id, row.progress, row.result["plan"]["steps"]))
            # The chain's time left follows from its steps' measured progress too.
            assert row.eta_at is not None
        return {}

    monkeypatch.setattr(recipe, "runner_of", lambda spec: half_way)
    monkeypatch.setattr(recipe, "follow_up_of", lambda spec: None)
    assert runner.run_job(factory, chain_id, recipe.run_recipe, SETTINGS) == "succeeded"

    with factory() as session:
        done = session.get(Job, chain_id)
        assert done is not None
        todo = [s for s in done.result["plan"]["steps"] if s["run"]]
    trainings = [s for s in todo if s["kind"] != "predict"]
    assert len(seen) == len(trainings) >= 1
    for index, (child_id, progress, steps) in enumerate(seen):
        # Half of step ``index``: the chain is that far, not at the step's start.
        assert progress == pytest.approx((index + 0.5) / len(todo))
        running = [s for s in steps if s["state"] == "running"]
        assert [s["job_id"] for s in running] == [child_id]
        assert all(s["state"] == "succeeded" for s in steps[: steps.index(running[0])] if s["run"])
    assert done.progress == 1.0
    assert all(s["state"] == "succeeded" for s in todo)
