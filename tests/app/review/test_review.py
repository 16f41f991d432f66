"""Review queue and pseudo-label confusion on both databases, from hand-made predictions
with known entropies and disagreements."""

from __future__ import annotations

import base64
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from app.db import utcnow
from app.images.models import Image
from app.jobs.models import Job
from app.labels.models import ImageLabel, PatchLabel
from app.modelversions.models import ModelVersion
from app.predictions.service import upsert_prediction
from app.retraining.service import held_out_set
from app.review.service import (
    SCORING_EVERY,
    RankedImage,
    contradiction,
    encode_cursor,
    ensemble_probs,
    entropy,
    interleave,
)
from ml.ensemble import ensemble_logits
from ml.labels import CellLabel, write_cell_labels
from tests.app.conftest import Api, assert_problem

CLASSES = ["Background", "Ferny", "Rounded", "Strappy"]
CERTAIN = [0.97, 0.01, 0.01, 0.01]
UNIFORM = [0.25, 0.25, 0.25, 0.25]


def certain(label: int) -> list[float]:
    probs = [0.01] * 4
    probs[label] = 0.97
    return probs


E_CERTAIN = float(entropy(np.asarray([CERTAIN]))[0])


class Survey:
    """A 2 x 2 project with active SeaFeats, SeaCLIP and ensemble versions; nothing is
    set aside for scoring unless ``held_out_share`` says so (the order is then the
    models' uncertainty alone)."""

    def __init__(self, api: Api, held_out_share: float = 0.0) -> None:
        self.api = api
        self.owner = api.user("owner@example.org")
        self.project_id = api.project(self.owner, grid_rows=2, grid_cols=2)["id"]
        policy = api.client.put(
            f"/api/v1/projects/{self.project_id}/retraining-policy",
            json={"held_out_share": held_out_share},
            headers=self.owner,
        )
        assert policy.status_code == 200, policy.text
        self.versions: dict[str, int] = {}
        with api.app.state.sessionmaker() as session:
            for kind in ("seafeats", "seaclip", "ensemble"):
                version = ModelVersion(
                    project_id=self.project_id,
                    kind=kind,
                    classes=CLASSES,
                    status="active",
                    promoted_at=utcnow(),
                    components=list(self.versions.values()) if kind == "ensemble" else [],
                )
                session.add(version)
                session.flush()
                self.versions[kind] = version.id
            session.commit()

    def image(
        self,
        name: str,
        label: int | None,
        *,
        ensemble: list[list[float]] | None = None,
        seafeats: list[list[float]] | None = None,
        seaclip: list[list[float]] | None = None,
        reviewed: list[tuple[int, int]] = (),  # type: ignore[assignment]
    ) -> int:
        with self.api.app.state.sessionmaker() as session:
            image = Image(
                project_id=self.project_id,
                sha256=f"{abs(hash(name)):064d}"[:64],
                original_filename=name,
                width=64,
                height=64,
                size_bytes=1,
                mime="image/jpeg",
            )
            session.add(image)
            session.flush()
            if label is not None:
                session.add(ImageLabel(image_id=image.id, label=label))
            for kind, probs in (
                ("ensemble", ensemble),
                ("seafeats", seafeats),
                ("seaclip", seaclip),
            ):
                if probs is not None:
                    upsert_prediction(
                        session, image.id, self.versions[kind], 2, 2, np.asarray(probs)
                    )
            for row, col in reviewed:
                session.add(PatchLabel(image_id=image.id, row=row, col=col, label=0))
            session.commit()
            return image.id

    def queue(self, **params: Any) -> Any:
        return self.api.client.get(
            f"/api/v1/projects/{self.project_id}/review-queue", params=params, headers=self.owner
        )

    def paged(self, limit: int) -> list[int]:
        """The queue's image ids, read page by page along its cursors."""
        seen: list[int] = []
        cursor = None
        while True:
            page = self.queue(limit=limit, **({"cursor": cursor} if cursor else {})).json()
            seen += [item["image_id"] for item in page["items"]]
            cursor = page["next_cursor"]
            if cursor is None:
                return seen


@pytest.fixture
def survey(api: Api) -> Survey:
    return Survey(api)


def test_queue_order_reasons_and_cells(survey: Survey) -> None:
    agree = [CERTAIN] * 4
    a = survey.image("a.jpg", 0, ensemble=agree, seafeats=agree, seaclip=agree)
    b = survey.image(
        "b.jpg", 0, ensemble=[CERTAIN, UNIFORM, CERTAIN, CERTAIN], seafeats=agree, seaclip=agree
    )
    c = survey.image(
        "c.jpg",
        0,
        ensemble=agree,
        seafeats=agree,
        seaclip=[CERTAIN, certain(2), CERTAIN, certain(2)],
    )
    d = survey.image(
        "d.jpg", 1, ensemble=[certain(3)] * 4, seafeats=[certain(3)] * 4, seaclip=[certain(3)] * 4
    )
    survey.image("e.jpg", 0, ensemble=[UNIFORM] * 4, reviewed=[(0, 0), (0, 1), (1, 0), (1, 1)])
    f = survey.image(
        "f.jpg",
        0,
        ensemble=[UNIFORM, CERTAIN, CERTAIN, CERTAIN],
        seafeats=agree,
        seaclip=agree,
        reviewed=[(0, 0)],
    )
    survey.image("g.jpg", 0)  # no predictions: nothing to rank

    response = survey.queue()
    assert response.status_code == 200, response.text
    body = response.json()
    assert [item["image_id"] for item in body["items"]] == [d, c, b, a, f]
    assert body["total"] == 5 and body["next_cursor"] is None
    assert body["models"] == survey.versions
    scores = {item["image_id"]: item for item in body["items"]}
    assert scores[d]["score"] == pytest.approx(E_CERTAIN + 1.0, abs=1e-5)
    assert scores[c]["score"] == pytest.approx(E_CERTAIN + 0.5 * 2 / 4, abs=1e-5)
    assert scores[b]["score"] == pytest.approx((1.0 + 3 * E_CERTAIN) / 4, abs=1e-5)
    assert scores[a]["score"] == pytest.approx(E_CERTAIN, abs=1e-5)
    assert scores[f]["score"] == pytest.approx(E_CERTAIN, abs=1e-5)

    assert [r["code"] for r in scores[d]["reasons"]] == ["contradicts_label"]
    assert "no cell is predicted Ferny" in scores[d]["reasons"][0]["detail"]
    assert [r["code"] for r in scores[c]["reasons"]] == ["models_disagree"]
    assert scores[c]["disagreements"] == 2
    assert [r["code"] for r in scores[b]["reasons"]] == ["uncertain"]
    assert scores[a]["reasons"] == []
    # Cells: most uncertain first; the disagreeing ones carry both models' labels.
    assert (scores[b]["cells"][0]["row"], scores[b]["cells"][0]["col"]) == (0, 1)
    assert scores[b]["cells"][0]["entropy"] == pytest.approx(1.0, abs=1e-5)
    top_c = scores[c]["cells"][0]
    assert top_c["disagree"] and top_c["labels_by_kind"] == {
        "seafeats": "Background",
        "seaclip": "Rounded",
    }
    # Reviewed cells are skipped.
    assert scores[f]["reviewed_cells"] == 1
    assert (0, 0) not in [(cell["row"], cell["col"]) for cell in scores[f]["cells"]]
    assert len(scores[f]["cells"]) == 3

    # Keyset pages give the same order.
    assert survey.paged(2) == [d, c, b, a, f]
    assert len(survey.queue(cells=1).json()["items"][0]["cells"]) == 1

    # By margin: certain cells have 1 - margin = 0.04, a uniform cell 1.
    margin = survey.queue(by="margin").json()
    assert margin["measure"] == "margin"
    by_id = {item["image_id"]: item for item in margin["items"]}
    assert by_id[b]["score"] == pytest.approx((1.0 + 3 * 0.04) / 4, abs=1e-4)


def test_ensemble_rebuilt_from_the_two_kinds(api: Api) -> None:
    survey = Survey(api)
    with api.app.state.sessionmaker() as session:
        version = session.get(ModelVersion, survey.versions["ensemble"])
        assert version is not None
        # Not over the active pair either, so no ensemble row serves.
        version.status, version.components = "retired", [version.id + 100]
        session.commit()
    sea = [[0.7, 0.1, 0.1, 0.1], CERTAIN, CERTAIN, [0.4, 0.3, 0.2, 0.1]]
    clip = [[0.6, 0.2, 0.1, 0.1], CERTAIN, certain(3), [0.1, 0.2, 0.3, 0.4]]
    image = survey.image("x.jpg", 0, seafeats=sea, seaclip=clip)
    body = survey.queue(cells=4).json()
    assert "ensemble" not in body["models"]
    [item] = body["items"]
    assert item["image_id"] == image and item["disagreements"] == 2
    expected = ensemble_logits(
        [torch.log(torch.tensor(sea)), torch.log(torch.tensor(clip))]
    ).numpy()
    cells = {(c["row"], c["col"]): c for c in item["cells"]}
    for index in range(4):
        cell = cells[divmod(index, 2)]
        assert cell["probs"] == pytest.approx(expected[index].tolist(), abs=1e-4)
        assert cell["entropy"] == pytest.approx(
            float(entropy(expected[index : index + 1])[0]), abs=1e-4
        )


def test_ensemble_probs_matches_ml_ensemble() -> None:
    rng = np.random.default_rng(0)
    logits = [torch.tensor(rng.normal(size=(6, 4))) for _ in range(2)]
    probs = [torch.softmax(t, dim=1).numpy() for t in logits]
    assert ensemble_probs(probs) == pytest.approx(ensemble_logits(logits).numpy(), abs=1e-6)


def test_contradiction_rules() -> None:
    labels = np.asarray
    assert (
        contradiction(labels([3, 3, 3, 3]), 1, CLASSES)
        == "labelled Ferny but no cell is predicted Ferny"
    )
    assert "3 of 4 cells are predicted Rounded" in (
        contradiction(labels([1, 2, 2, 2]), 1, CLASSES) or ""
    )
    assert contradiction(labels([1, 1, 2, 0]), 1, CLASSES) is None
    assert contradiction(labels([0, 0, 1, 0]), 1, CLASSES) is None  # some Ferny, rest sand
    assert "predicted seagrass" in (contradiction(labels([1, 2, 3, 0]), 0, CLASSES) or "")
    assert contradiction(labels([0, 0, 3, 0]), 0, CLASSES) is None
    assert contradiction(labels([3, 3]), None, CLASSES) is None


def test_queue_hostile_and_access(survey: Survey) -> None:
    survey.image("a.jpg", 0, ensemble=[UNIFORM] * 4)
    for params, words in (
        ({"cursor": "not-a-cursor"}, "cursor"),
        ({"cursor": "aW5mOjE"}, "cursor"),  # "inf:1"
        ({"limit": 0}, "limit"),
        ({"limit": 10_000}, "limit"),
        ({"by": "vibes"}, "by"),
    ):
        assert words in assert_problem(survey.queue(**params), 422)["detail"]
    stranger = survey.api.user("stranger@example.org")
    url = f"/api/v1/projects/{survey.project_id}/review-queue"
    assert_problem(survey.api.client.get(url, headers=stranger), 404)
    assert_problem(survey.api.client.get(url), 401)
    assert_problem(
        survey.api.client.get("/api/v1/projects/999999/review-queue", headers=survey.owner), 404
    )
    # A project without active models has an empty queue.
    other = survey.api.project(survey.owner, name="Empty")
    body = survey.api.client.get(
        f"/api/v1/projects/{other['id']}/review-queue", headers=survey.owner
    ).json()
    assert body["items"] == [] and body["total"] == 0


def test_pseudo_label_confusion(survey: Survey, tmp_path: Path) -> None:
    url = f"/api/v1/projects/{survey.project_id}/pseudo-label-confusion"
    body = survey.api.client.get(url, headers=survey.owner).json()
    assert body["pseudo_label_job_id"] is None and "no pseudo-labels" in body["note"]

    ferny = survey.image("ferny.jpg", 1)
    strappy = survey.image("strappy.jpg", 3)
    # CLIP said: ferny image cells (0,0) Ferny, (0,1) Background, (1,0) Ferny, (1,1) Ferny;
    # strappy image cells all Strappy.
    rows = [
        CellLabel(f"Ferny/{ferny}.jpg", 0, 0, "Ferny"),
        CellLabel(f"Ferny/{ferny}.jpg", 0, 1, "Background"),
        CellLabel(f"Ferny/{ferny}.jpg", 1, 0, "Ferny"),
        CellLabel(f"Ferny/{ferny}.jpg", 1, 1, "Ferny"),
    ] + [CellLabel(f"Strappy/{strappy}.jpg", r, c, "Strappy") for r in range(2) for c in range(2)]
    csv_path = write_cell_labels(tmp_path / "pseudo.csv", rows)
    stored = survey.api.app.state.storage.put_bytes(csv_path.read_bytes())
    with survey.api.app.state.sessionmaker() as session:
        job = Job(
            project_id=survey.project_id,
            kind="pseudo_label",
            state="succeeded",
            result={"cells_key": stored.key, "cells": 8},
            inputs={},
        )
        session.add(job)
        # Humans: ferny (0,0) Ferny, (0,1) Ferny, (1,0) Background; strappy (0,0) Background.
        for image_id, row, col, label in (
            (ferny, 0, 0, 1),
            (ferny, 0, 1, 1),
            (ferny, 1, 0, 0),
            (strappy, 0, 0, 0),
        ):
            session.add(
                PatchLabel(image_id=image_id, row=row, col=col, label=label, source="human")
            )
        session.commit()
        job_id = job.id
    response = survey.api.client.get(url, headers=survey.owner)
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["classes"] == CLASSES and body["pseudo_label_job_id"] == job_id
    assert body["source"] == {"kind": "pseudo_label_job", "id": job_id}
    assert body["cells_compared"] == 4
    expected = np.zeros((4, 4), dtype=int)
    expected[1, 1] += 1  # Ferny, CLIP Ferny
    expected[1, 0] += 1  # Ferny, CLIP Background
    expected[0, 1] += 1  # Background, CLIP Ferny
    expected[0, 3] += 1  # Background, CLIP Strappy
    assert body["matrix"] == expected.tolist()
    assert body["agreement"] == pytest.approx(0.25)
    assert body["per_class"]["Ferny"]["recall"] == pytest.approx(0.5)
    assert (
        survey.api.client.get(url, params={"job_id": job_id}, headers=survey.owner).json() == body
    )
    assert_problem(
        survey.api.client.get(url, params={"job_id": job_id + 100}, headers=survey.owner), 404
    )
    stranger = survey.api.user("stranger@example.org")
    assert_problem(survey.api.client.get(url, headers=stranger), 404)

    # Without a pseudo-label job: a SeaCLIP version's own (inline) pseudo-labels.
    with survey.api.app.state.sessionmaker() as session:
        session.delete(session.get(Job, job_id))
        seaclip = session.get(ModelVersion, survey.versions["seaclip"])
        assert seaclip is not None
        seaclip.hyperparameters = {"pseudo_labels": {"cells_key": stored.key}}
        session.commit()
    inline = survey.api.client.get(url, headers=survey.owner).json()
    assert inline["source"] == {"kind": "model_version", "id": survey.versions["seaclip"]}
    assert inline["matrix"] == expected.tolist() and inline["pseudo_label_job_id"] is None


def ranked(image_id: int, score: float) -> RankedImage:
    return RankedImage(image_id, f"{image_id}.jpg", None, score, 0.0, 0.0, 0, 0, 4, [], [])


def test_interleave_puts_an_image_for_scoring_first_and_every_fourth() -> None:
    scoring = [ranked(100 + i, 0.1) for i in range(3)]
    training = [ranked(i, 0.9) for i in range(8)]
    order = [item.image_id for item in interleave(scoring, training)]
    assert SCORING_EVERY == 4
    assert order == [100, 0, 1, 2, 101, 3, 4, 5, 102, 6, 7]
    # Among the first 8, two are set aside for scoring, whatever the models' scores.
    assert sum(1 for i in order[:8] if i >= 100) == 2
    # A page starting at place 6 continues the same pattern; a stream that runs out
    # leaves the places to the other.
    assert [i.image_id for i in interleave(scoring, training[:2], 6)] == [0, 1, 100, 101, 102]
    assert [i.image_id for i in interleave([], training[:2])] == [0, 1]


def test_queue_weaves_in_and_marks_the_images_for_scoring(api: Api) -> None:
    survey = Survey(api, held_out_share=0.2)
    ids = [
        survey.image(f"img_{i:02d}.jpg", 0, ensemble=[UNIFORM if i % 3 else CERTAIN] * 4)
        for i in range(16)
    ]
    with api.app.state.sessionmaker() as session:
        held = held_out_set(session, survey.project_id)
    # At least the minimum for a small project, however the share's hash falls.
    assert len(held) >= 3 and held <= set(ids)
    body = survey.queue().json()
    items = body["items"]
    assert body["total"] == 16 and body["for_scoring"] == len(held)
    assert {item["image_id"] for item in items if item["for_scoring"]} == held
    # The mark is the first of the reasons the queue gives, in words.
    for item in items:
        codes = [r["code"] for r in item["reasons"]]
        assert (codes[:1] == ["for_scoring"]) is item["for_scoring"], item
        if item["for_scoring"]:
            assert "never used to train" in item["reasons"][0]["detail"]
    flags = [item["for_scoring"] for item in items]
    assert flags[0] and flags[SCORING_EVERY] and sum(flags[:8]) >= 2
    # Each stream keeps the models' ranking, woven as interleave() weaves them.
    streams = {}
    for stream in (True, False):
        keys = sorted((-i["score"], i["image_id"]) for i in items if i["for_scoring"] is stream)
        streams[stream] = [ranked(image_id, -score) for score, image_id in keys]
    woven = interleave(streams[True], streams[False])
    assert [item["image_id"] for item in items] == [item.image_id for item in woven]
    # Pages of 3 give the same queue.
    assert survey.paged(3) == [item["image_id"] for item in items]


def test_queue_rejects_cursors_it_did_not_give(survey: Survey) -> None:
    survey.image("a.jpg", 0, ensemble=[UNIFORM] * 4)
    assert encode_cursor(1, None, (0.5, 3))
    for raw in (b"-1|-|-", b"1|x:1|-", b"1|nan:1|-", b"1|-", b"1|-|-|-"):
        cursor = base64.urlsafe_b64encode(raw).decode().rstrip("=")
        assert "cursor" in assert_problem(survey.queue(cursor=cursor), 422)["detail"]


def test_image_detail_says_whether_it_is_set_aside_for_scoring(api: Api) -> None:
    survey = Survey(api, held_out_share=0.2)
    ids = [survey.image(f"p{i}.jpg", 0, ensemble=[UNIFORM] * 4) for i in range(8)]
    with api.app.state.sessionmaker() as session:
        held = held_out_set(session, survey.project_id)
    assert len(held) >= 2  # 8 photos: the minimum is 2
    for image_id in ids:
        body = api.client.get(f"/api/v1/images/{image_id}", headers=survey.owner).json()
        assert body["for_scoring"] is (image_id in held)
    # Hostile reads: another user's image, an unknown one, not an id.
    stranger = api.user("stranger@example.org")
    assert_problem(api.client.get(f"/api/v1/images/{ids[0]}", headers=stranger), 404)
    assert_problem(api.client.get("/api/v1/images/999999", headers=survey.owner), 404)
    assert api.client.get("/api/v1/images/abc", headers=survey.owner).status_code == 422
    assert api.client.get(f"/api/v1/images/{ids[0]}").status_code == 401
