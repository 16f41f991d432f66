"""/predict takes its decoded image's memory from the process-wide budget."""

from __future__ import annotations

from app.imagebudget import ImageMemoryBudget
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
