"""/predict takes its decoded image's memory from the process-wide budget."""

from __future__ import annotations

import os
import threading

from app.imagebudget import DECODE_NICENESS, ImageMemoryBudget
from app.inference.state import get_state
from tests.app.conftest import assert_problem
from tests.app.inference.conftest import InferEnv
from tests.app.test_imagebudget import bomb_png


def test_predict_answers_503_when_no_image_memory_is_free(infer_env: InferEnv) -> None:
    api = infer_env.api
    budget: ImageMemoryBudget = api.app.state.image_budget
    budget.wait_s = 0.3
    held = budget.acquire(budget.limit)
    try:
        busy = api.client.post(
            "/api/v1/predict",
            params={"project_id": infer_env.project_id},
            content=bomb_png(600, 400),
            headers={**infer_env.owner, "Content-Type": "image/png"},
        )
    finally:
        budget.release(held)
    assert_problem(busy, 503)
    assert int(busy.headers["retry-after"]) >= 1
    ok = api.client.post(
        "/api/v1/predict",
        params={"project_id": infer_env.project_id},
        content=bomb_png(600, 400),
        headers={**infer_env.owner, "Content-Type": "image/png"},
    )
    assert ok.status_code == 200, ok.text
    assert budget.in_use == 0 and budget.peak > 0


def test_predictions_run_at_the_decode_threads_lower_priority(infer_env: InferEnv) -> None:
    """A second of inference must not starve a quick request on a busy CPU."""
    state = get_state(infer_env.api.app)

    def own_priority() -> int:
        return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    assert state.executor.submit(own_priority).result() >= DECODE_NICENESS
    assert own_priority() < DECODE_NICENESS
