"""The predict settings reach the workers too: with patch size, precision and device
changed, a stored prediction (a real worker's predict job) is what ``/predict`` gives."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from app.config import Settings
from app.queue import get_queue_client
from tests.app.conftest import Api
from tests.app.helpers import jpeg_bytes
from tests.app.inference.conftest import make_env
from tests.app.inference.test_batch import FINISHED, submit, upload
from tests.support.worker import WorkerProcess, wait_for, worker_env

# Each away from its default: a bundle trained at 32 px read at 48 px, fp32 forced
# where "auto" may pick bf16 on a CPU with bf16 units, the device named.
CHANGED: dict[str, Any] = {
    "predict_patch_size": 48,
    "predict_precision": "fp32",
    "predict_device": "cpu",
}


def test_stored_predictions_follow_the_predict_settings(
    api: Api, bundle_files: dict[str, bytes], settings: Settings, tmp_path: Path
) -> None:
    env = make_env(api, bundle_files, predict_rate_per_minute=0, **CHANGED)
    broker_dir = tmp_path / "broker"
    api.app.state.queue = get_queue_client(Settings(broker_url="", broker_dir=broker_dir))
    photo = jpeg_bytes(160, 100, (40, 150, 70))
    image_ids = upload(env, [("photo.jpg", photo)])
    version_id = env.versions["seafeats"]
    job = submit(env, image_ids=image_ids, model_version_id=version_id)
    assert job.status_code == 202, job.text

    extra = {f"SEAGRASS_{name.upper()}": str(value) for name, value in CHANGED.items()}
    worker = WorkerProcess(
        worker_env(settings.database_url, settings.storage_dir, "", broker_dir, **extra),
        tmp_path / "worker.log",
    ).wait_ready()
    try:
        done = wait_for(
            api.app.state.sessionmaker,
            job.json()["id"],
            lambda j: j.state in FINISHED,
            120,
            worker=worker,
        )
        assert done.state == "succeeded", (done.error, worker.text()[-3000:])
    finally:
        worker.discard()

    results = api.client.get(job.json()["results_url"], headers=env.owner)
    assert results.status_code == 200, results.text
    stored = [patch["probs"] for patch in results.json()["items"][0]["patches"]]
    sync = api.client.post(
        "/api/v1/predict",
        params={"model_version_id": version_id},
        content=photo,
        headers={**env.owner, "Content-Type": "image/jpeg"},
    )
    assert sync.status_code == 200, sync.text
    # The same model on the same configuration: equal up to float summation order.
    np.testing.assert_allclose(stored, [p["probs"] for p in sync.json()["patches"]], atol=1e-4)
