"""``GET /api/v1/capabilities``: weights present, device, and which queues have a worker."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

from app.config import Settings
from app.installation import service
from app.installation.catalog import WeightKind
from app.installation.models import WorkerHeartbeat
from app.installation.weights import install_file
from tests.app.conftest import Api, assert_problem


def test_needs_a_signed_in_user(api: Api) -> None:
    assert_problem(api.client.get("/api/v1/capabilities"), 401)


def test_a_fresh_install_says_what_is_missing(api: Api) -> None:
    body = api.client.get("/api/v1/capabilities", headers=api.user("a@lab.org")).json()
    assert body["clip"]["available"] is False
    assert "SeaCLIP" in body["clip"]["reason"]
    assert "seagrass weights" in body["clip"]["how_to_add"]
    assert body["imagenet_resnet18"]["available"] is False
    assert body["device"] == "cpu"
    assert body["broker"] in ("embedded", "redis")
    assert set(body["queues"]) == {"cpu", "train", "inference"}
    assert not any(queue["live"] for queue in body["queues"].values())


def test_live_queues_follow_heartbeats(api: Api) -> None:
    headers = api.user("a@lab.org")
    with api.app.state.sessionmaker() as session:
        service.record_heartbeat(session, "gpu@lab", 11, ["train"], "cuda:0 (test GPU)")
        service.record_heartbeat(session, "cpu@lab", 12, ["cpu", "inference"], "cpu")
        # A worker not heard from for a minute is not live.
        service.record_heartbeat(session, "old@lab", 13, ["cpu"], "cpu")
        old = session.get(WorkerHeartbeat, "old@lab#13")
        assert old is not None
        old.seen_at = old.seen_at - dt.timedelta(minutes=1)
        session.commit()
    queues = api.client.get("/api/v1/capabilities", headers=headers).json()["queues"]
    assert [w["name"] for w in queues["train"]["workers"]] == ["gpu@lab#11"]
    assert queues["train"]["workers"][0]["device"] == "cuda:0 (test GPU)"
    assert [w["name"] for w in queues["cpu"]["workers"]] == ["cpu@lab#12"]
    assert all(queue["live"] for queue in queues.values())
    with api.app.state.sessionmaker() as session:
        service.forget_worker(session, "gpu@lab", 11)
        assert service.live_queues(session, api.app.state.settings)["train"] == []
    queues = api.client.get("/api/v1/capabilities", headers=headers).json()["queues"]
    assert queues["train"] == {"live": False, "workers": []}


def test_installed_clip_is_reported_and_its_path_only_to_admins(
    api: Api, settings: Settings, tiny_clip_files: tuple[Path, Path]
) -> None:
    config, checkpoint = tiny_clip_files
    install_file(
        settings.weights_dir,
        WeightKind.clip,
        checkpoint,
        title="CLIP TinyCLIP",
        origin="imported",
        clip_model_config=config,
    )
    member = api.client.get("/api/v1/capabilities", headers=api.user("m@lab.org")).json()
    assert member["clip"] == {
        "available": True,
        "name": "CLIP TinyCLIP",
        "path": None,
        "reason": None,
        "how_to_add": None,
    }
    admin = api.client.get("/api/v1/capabilities", headers=api.user("a@lab.org", admin=True))
    assert Path(admin.json()["clip"]["path"]).parent == settings.weights_dir / "clip"
