"""``GET /api/v1/ui-config`` serves the library's and the service's tables as they are
defined, and a project made with the served defaults is the project the API makes."""

from __future__ import annotations

from app.images.metadata import METADATA_COLUMNS
from app.projects.models import DEFAULT_COLS, DEFAULT_ROWS
from app.projects.service import MAX_GROUPS
from ml.classes import ALL_SEAGRASS, DEFAULT_CLASSES
from ml.clip.prompts import BACKGROUND_PROMPTS, SEAGRASS_PROMPTS
from ml.cover_scales import SCALES, class_names
from ml.grid import MAX_GRID
from ml.palette import BACKGROUND_HEX, OKABE_ITO_HEX, default_colours
from tests.app.conftest import Api, assert_problem

URL = "/api/v1/ui-config"


def test_needs_a_signed_in_user(api: Api) -> None:
    assert_problem(api.client.get(URL), 401)
    assert_problem(api.client.get(URL, headers={"Authorization": "Bearer not-a-token"}), 401)


def test_serves_exactly_the_defined_tables(api: Api) -> None:
    response = api.client.get(URL, headers=api.user("a@lab.org"))
    assert response.status_code == 200
    assert response.json() == {
        "default_classes": [
            {"name": name, "colour": colour}
            for name, colour in zip(DEFAULT_CLASSES, default_colours(DEFAULT_CLASSES), strict=True)
        ],
        "default_prompts": {
            "background": list(BACKGROUND_PROMPTS),
            "seagrass": list(SEAGRASS_PROMPTS),
        },
        "palette": {"background": BACKGROUND_HEX, "colours": list(OKABE_ITO_HEX)},
        "grid": {"default_rows": DEFAULT_ROWS, "default_cols": DEFAULT_COLS, "max": MAX_GRID},
        "metadata_columns": list(METADATA_COLUMNS),
        "cover": {
            "cover_classes": ["0-5", "5-25", "25-50", "50-75", "75-100"],
            "scales": [
                {
                    "key": s.key,
                    "name": s.name,
                    "bounds": list(s.bounds),
                    "classes": class_names(s.bounds),
                    "note": s.note,
                }
                for s in SCALES
            ],
            "lowest_edge": 0.0,
            "highest_edge": 100.0,
            "min_bins": 2,
            "max_bins": 10,
            "example": "0, 10, 30, 70, 100",
            "all_seagrass": ALL_SEAGRASS,
            "max_groups": MAX_GROUPS,
            "max_group_name": 100,
        },
    }


def test_the_served_defaults_are_a_new_projects_defaults(api: Api) -> None:
    """What the new-project form fills in is what the API stores when given nothing."""
    owner = api.user("owner@lab.org")
    config = api.client.get(URL, headers=owner).json()
    bare = api.project(owner)
    assert bare["classes"] == config["default_classes"]
    assert bare["prompts"] == config["default_prompts"]
    assert (bare["grid_rows"], bare["grid_cols"]) == (
        config["grid"]["default_rows"],
        config["grid"]["default_cols"],
    )
    from_form = api.project(
        owner,
        classes=config["default_classes"],
        prompts=config["default_prompts"],
        grid_rows=config["grid"]["max"],
        grid_cols=config["grid"]["max"],
    )
    assert from_form["grid_rows"] == from_form["grid_cols"] == MAX_GRID


def test_the_served_grid_limit_is_the_one_the_api_enforces(api: Api) -> None:
    owner = api.user("owner@lab.org")
    limit = api.client.get(URL, headers=owner).json()["grid"]["max"]
    too_big = api.client.post(
        "/api/v1/projects", json={"name": "Big", "grid_rows": limit + 1}, headers=owner
    )
    assert_problem(too_big, 422)
    project = api.project(owner)
    update = api.client.patch(
        f"/api/v1/projects/{project['id']}", json={"grid_cols": limit + 1}, headers=owner
    )
    assert_problem(update, 422)


def test_only_reads(api: Api) -> None:
    headers = api.user("a@lab.org")
    for method in ("post", "put", "patch", "delete"):
        assert_problem(api.client.request(method, URL, headers=headers, json={}), 405)
