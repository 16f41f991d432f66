"""Property-based tests of the whole API from its OpenAPI schema (schemathesis).

Every operation is called with generated inputs as an authenticated project admin;
path ids point at a real project, image and model version most of the time, so
requests get past the 404s into the handlers. Checks: no 5xx, and every response
matches its documented schema and content type. Kept to a few examples per
operation so the suite stays fast; SQLite only (the API tests cover PostgreSQL).
"""

from __future__ import annotations

import io
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, Phase, settings
from PIL import Image as PILImage
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
)

from app.auth import service as auth_service
from app.config import Settings
from app.main import create_app

MAX_EXAMPLES = 3
# Destructive operations act on spare objects, so the seeded project, image, user and
# token stay usable for every operation after them.
_SPARE = {
    ("DELETE", "/api/v1/projects/{project_id}"): {"project_id": "spare_project_id"},
    ("DELETE", "/api/v1/images/{image_id}"): {"image_id": "spare_image_id"},
}


def _jpeg(seed: int) -> bytes:
    out = io.BytesIO()
    PILImage.new("RGB", (64, 40), (30, 20 * seed, 60)).save(out, format="JPEG")
    return out.getvalue()


def _settings(root: Path) -> Settings:
    return Settings(
        database_url=f"sqlite:///{root / 'schemathesis.db'}",
        storage_dir=root / "files",
        secret_key="schemathesis",
        max_upload_bytes=2 * 1024 * 1024,
        max_request_bytes=8 * 1024 * 1024,
        frontend_dir=root / "no-frontend",
    )


def _load_schema() -> Any:
    # Only the schema is needed at collection time: an app that never touches its DB.
    with tempfile.TemporaryDirectory() as root:
        app = create_app(_settings(Path(root)))
        document = app.openapi()
        app.state.engine.dispose()
    return schemathesis.openapi.from_dict(document)


schema = _load_schema()


@pytest.fixture(scope="module")
def seeded(
    sqlite_template: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[dict[str, Any]]:
    root = tmp_path_factory.mktemp("schemathesis")
    shutil.copyfile(sqlite_template, root / "schemathesis.db")
    app = create_app(_settings(root))
    with app.state.sessionmaker() as session:
        # Generated ids are mostly small: the spare objects get the low ids.
        spare_user = auth_service.create_user(session, "spare@example.org", "spare-password-1")
        spare_token, _ = auth_service.create_api_token(session, spare_user, "spare")
        user = auth_service.create_user(
            session, "fuzz@example.org", "fuzz-password-1", may_create_projects=True
        )
        _, token = auth_service.create_api_token(session, user, "schemathesis")
        session.commit()
        ids: dict[str, int] = {"user_id": spare_user.id, "token_id": spare_token.id}
    headers = {"Authorization": f"Bearer {token}"}
    with TestClient(app) as client:
        for name in ("spare", "Fuzz"):
            project = client.post("/api/v1/projects", json={"name": name}, headers=headers)
            assert project.status_code == 201, project.text
            ids["spare_project_id" if name == "spare" else "project_id"] = project.json()["id"]
        pid = ids["project_id"]
        response = client.post(
            f"/api/v1/projects/{pid}/members",
            json={"email": "spare@example.org", "role": "viewer"},
            headers=headers,
        )
        assert response.status_code == 201, response.text
        for name in ("spare", "image"):
            upload = client.post(
                f"/api/v1/projects/{pid}/images",
                files=[("files", (f"{name}.jpg", _jpeg(len(name)), "image/jpeg"))],
                headers=headers,
            )
            assert upload.status_code == 200, upload.text
            image_id = upload.json()["files"][0]["image_id"]
            ids["spare_image_id" if name == "spare" else "image_id"] = image_id
        yield {"app": app, "headers": headers, "ids": ids}
    app.state.engine.dispose()


@schema.parametrize()
@settings(
    max_examples=MAX_EXAMPLES,
    deadline=None,
    phases=[Phase.explicit, Phase.generate],
    suppress_health_check=list(HealthCheck),
)
def test_api_conforms_to_its_schema(case: Any, seeded: dict[str, Any]) -> None:
    if case.path.endswith("/jobs/events"):
        # A server-sent event stream stays open for `timeout` seconds: keep it short.
        case.query = {**(case.query or {}), "timeout": 0.2}
    ids = seeded["ids"]
    spare = _SPARE.get((case.method.upper(), case.path), {})
    for name in case.path_parameters or {}:
        source = spare.get(name, name)
        if source in ids:
            case.path_parameters[name] = ids[source]
    case.call_and_validate(
        app=seeded["app"],
        headers=seeded["headers"],
        checks=[not_a_server_error, response_schema_conformance, content_type_conformance],
    )
