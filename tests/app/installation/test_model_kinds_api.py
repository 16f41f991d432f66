"""``GET /api/v1/model-kinds`` serves the ``ml.kinds`` registry; kind names in request
bodies are checked against the same registry."""

from __future__ import annotations

from ml.kinds import ENSEMBLE_MEMBERS, MODEL_KINDS_REGISTRY
from tests.app.conftest import Api, assert_problem


def test_needs_a_signed_in_user(api: Api) -> None:
    assert_problem(api.client.get("/api/v1/model-kinds"), 401)


def test_lists_the_registry_with_names_for_people(api: Api) -> None:
    body = api.client.get("/api/v1/model-kinds", headers=api.user("a@lab.org")).json()
    assert [k["name"] for k in body] == list(MODEL_KINDS_REGISTRY)
    by_name = {k["name"]: k for k in body}
    assert by_name["seaclip"]["title"] == "SeaCLIP"
    assert by_name["simclr"] == {
        "name": "simclr",
        "title": "SimCLR encoder",
        "artefact": "encoder",
        "description": MODEL_KINDS_REGISTRY["simclr"].description,
        "job_kind": "pretrain_simclr",
        "ensemble_member": False,
    }
    assert tuple(k["name"] for k in body if k["ensemble_member"]) == ENSEMBLE_MEMBERS


def test_retraining_kinds_are_the_registry_members(api: Api) -> None:
    owner = api.user("owner@example.org")
    url = f"/api/v1/projects/{api.project(owner)['id']}/retraining-policy"
    members = list(ENSEMBLE_MEMBERS)
    saved = api.client.put(url, json={"kinds": members[::-1]}, headers=owner)
    assert saved.status_code == 200 and saved.json()["kinds"] == members[::-1]
    # A kind the registry knows but retraining does not train, and one nobody knows:
    # the 422 names the kinds that are allowed.
    for kind in ("ensemble", "yolo"):
        for body in ({"kinds": [kind]}, {"train_params": {kind: {"epochs": 1}}}):
            detail = assert_problem(api.client.put(url, json=body, headers=owner), 422)["detail"]
            assert repr(kind) in detail and all(m in detail for m in members), detail
    schema = api.client.get("/api/v1/openapi.json").json()["components"]["schemas"]["PolicyWrite"]
    kinds = schema["properties"]["kinds"]["anyOf"][0]
    assert kinds["items"]["enum"] == members and kinds["maxItems"] == len(members)
