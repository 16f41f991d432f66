"""The One Train endpoints: the plan before anything starts (SeaCLIP's skip reason in
plain words when no CLIP weights are installed), starting the chain, 409 for a second
press, the policy's training settings, and hostile requests."""

from __future__ import annotations

from sqlalchemy import select

from app.flows.recipe import plan_recipe
from app.jobs.kinds import JOB_KINDS
from app.jobs.models import Job
from app.jobs.params import TrainRecipeParams
from tests.app.conftest import JobsEnv, assert_problem
from tests.app.helpers import jpeg_bytes


def test_plan_says_before_it_starts_that_seaclip_is_skipped_and_why(jobs_env: JobsEnv) -> None:
    body = jobs_env.api.client.get(f"{jobs_env.base}/train", headers=jobs_env.owner).json()
    steps = {s["step"]: s for s in body["plan"]["steps"]}
    assert list(steps) == ["simclr", "seafeats", "pseudo_label", "seaclip", "predict"]
    assert steps["seafeats"]["run"] and steps["predict"]["run"]
    # SeaFeats starts from EfficientNet-Lite0's ImageNet weights: no SimCLR by default.
    # The reason is in plain words; the technical detail, with how to ask for SimCLR
    # anyway, is apart (the UI folds it away).
    assert not steps["simclr"]["run"]
    why = steps["simclr"]["why"]
    assert why.startswith("skipped, not needed") and "millions of photos" in why
    for jargon in ("SimCLR", "init", "ImageNet", "efficientnet", "pays"):
        assert jargon not in why
    assert "efficientnet_lite0's ImageNet weights" in steps["simclr"]["detail"]
    assert '"simclr"' in steps["simclr"]["detail"]
    # What each step that runs gives, from the job-kind registry.
    assert steps["seafeats"]["why"] == "learns to map each patch of a photo from your image tags"
    assert not steps["pseudo_label"]["run"] and not steps["seaclip"]["run"]
    no_clip = "skipped: this server has no CLIP weights"
    assert steps["pseudo_label"]["why"] == steps["seaclip"]["why"] == no_clip
    # The missing weights are said once, for the whole plan: who can fix it, and how
    # (also without internet: where the file comes from).
    plan = body["plan"]
    assert "The person who runs the server can add" in plan["notice"]
    assert "seagrass weights import" in plan["notice_how"]
    assert "ViT-B-32.pt" in plan["notice_how"] and "https://" in plan["notice_how"]
    assert "without internet" in plan["notice_how"]
    assert all("weights import" not in (s["detail"] or "") for s in plan["steps"])
    assert "SeaCLIP will be skipped" in body["plan"]["summary"]
    assert body["job"] is None and body["serving"]["label"] == "no model yet"


def test_train_starts_one_chain_with_the_policy_settings_and_a_second_press_is_409(
    jobs_env: JobsEnv,
) -> None:
    client, base, owner = jobs_env.api.client, jobs_env.base, jobs_env.owner
    tiny = {"epochs": 2, "patch_size": 32}
    saved = client.put(
        f"{base}/retraining-policy", json={"train_params": {"seafeats": tiny}}, headers=owner
    )
    assert saved.status_code == 200, saved.text
    started = client.post(f"{base}/train", json={"simclr": {"epochs": 1}}, headers=owner)
    assert started.status_code == 202, started.text
    job = started.json()["job"]
    assert job["kind"] == "train" and job["state"] == "queued"
    assert job["inputs"]["simclr"]["epochs"] == 1
    assert (
        job["inputs"]["seafeats"]["epochs"] == 2 and job["inputs"]["seafeats"]["patch_size"] == 32
    )
    assert job["inputs"]["seaclip"]["epochs"] == 10  # its own default
    assert len(jobs_env.messages()) == 1
    again = client.post(f"{base}/train", headers=owner)
    assert_problem(again, 409)
    assert again.json()["existing_job"]["id"] == job["id"]
    assert len(jobs_env.messages()) == 1
    assert client.get(f"{base}/train", headers=owner).json()["job"]["id"] == job["id"]


def test_asking_for_simclr_or_a_random_init_backbone_plans_the_pretraining(
    jobs_env: JobsEnv,
) -> None:
    client, base, owner = jobs_env.api.client, jobs_env.base, jobs_env.owner
    body = {"seafeats": {"init": "simclr"}, "simclr": {"colour_jitter": 0.8}}
    started = client.post(f"{base}/train", json=body, headers=owner)
    assert started.status_code == 202, started.text
    steps = {s["step"]: s for s in started.json()["plan"]["steps"]}
    assert steps["simclr"]["run"] and "starting point" in steps["simclr"]["why"]
    assert steps["simclr"]["why"] == JOB_KINDS["pretrain_simclr"].gives
    inputs = started.json()["job"]["inputs"]
    # SimCLR pretrains SeaFeats' network, whichever it is.
    assert inputs["simclr"]["backbone"] == inputs["seafeats"]["backbone"] == "efficientnet_lite0"
    assert inputs["simclr"]["colour_jitter"] == 0.8
    with jobs_env.api.app.state.sessionmaker() as session:
        resnet = TrainRecipeParams.model_validate({"seafeats": {"backbone": "resnet18"}})
        plan = plan_recipe(
            session, jobs_env.survey.project_id, jobs_env.api.app.state.settings, resnet
        )
    assert plan.steps[0].run  # ResNet-18 has no packaged ImageNet weights: SimCLR pays
    assert resnet.simclr.backbone == "resnet18"


def test_identical_job_answers_409_with_that_job(jobs_env: JobsEnv) -> None:
    client, base, owner = jobs_env.api.client, jobs_env.base, jobs_env.owner
    body = {"kind": "export", "params": {"format": "cells"}}
    first = client.post(f"{base}/jobs", json=body, headers=owner)
    assert first.status_code == 202, first.text
    second = client.post(f"{base}/jobs", json=body, headers=owner)
    assert_problem(second, 409)
    assert second.json()["existing_job"]["id"] == first.json()["id"]
    other = client.post(
        f"{base}/jobs", json={"kind": "export", "params": {"format": "coco"}}, headers=owner
    )
    assert other.status_code == 202, other.text


def test_job_that_cannot_succeed_offers_no_retry(jobs_env: JobsEnv) -> None:
    api = jobs_env.api
    with api.app.state.sessionmaker() as session:
        job = Job(
            project_id=jobs_env.survey.project_id,
            kind="pseudo_label",
            state="failed",
            inputs={},
            error="No CLIP weights are installed on this machine",
            message="No CLIP weights are installed on this machine",
            result={"retryable": False},
        )
        session.add(job)
        session.commit()
        job_id = job.id
    response = api.client.post(f"{jobs_env.base}/jobs/{job_id}/retry", headers=jobs_env.owner)
    assert_problem(response, 409)
    assert "cannot succeed by running it again" in response.json()["detail"]
    with api.app.state.sessionmaker() as session:
        assert session.scalars(select(Job).where(Job.retry_of == job_id)).first() is None


def test_hostile_train_requests(jobs_env: JobsEnv) -> None:
    api = jobs_env.api
    client, base, owner = api.client, jobs_env.base, jobs_env.owner
    for body in (
        {"seafeats": {"epochs": 0}},
        {"nope": {}},
        {"seafeats": "ten"},
        [1, 2],
        {"simclr": {"colour_jitter": 1.5}},
        {"simclr": {"colour_jitter": "strong"}},
    ):
        assert_problem(client.post(f"{base}/train", json=body, headers=owner), 422)
    assert_problem(client.post("/api/v1/projects/999999/train", headers=owner), 404)
    stranger = api.user("stranger@example.org")
    assert_problem(client.post(f"{base}/train", headers=stranger), 404)
    # A backbone that does not exist, or a SimCLR encoder of another network than SeaFeats'.
    for body in (
        {"seafeats": {"backbone": "vgg99"}},
        {"simclr": {"backbone": "resnet18"}, "seafeats": {"backbone": "efficientnet_lite0"}},
        {"seaclip": {"init": "simclr"}},
    ):
        response = client.post(f"{base}/train", json=body, headers=owner)
        assert_problem(response, 422)
    assert (
        "unknown backbone 'vgg99'"
        in client.post(
            f"{base}/train", json={"seafeats": {"backbone": "vgg99"}}, headers=owner
        ).text
    )
    assert_problem(client.get(f"{base}/train", headers=stranger), 404)
    # A project without tagged images cannot train yet: said at once, nothing queued.
    empty = api.project(owner)["id"]
    response = client.post(f"/api/v1/projects/{empty}/train", headers=owner)
    assert_problem(response, 422)
    assert "no tagged images" in response.json()["detail"]
    assert jobs_env.messages() == []


def test_train_says_before_anyone_presses_why_it_cannot_start_and_what_to_do(
    jobs_env: JobsEnv,
) -> None:
    client, owner = jobs_env.api.client, jobs_env.owner
    empty = jobs_env.api.project(owner)["id"]
    base = f"/api/v1/projects/{empty}"
    blocked = client.get(f"{base}/train", headers=owner).json()["blocked"]
    assert "no photos at all" in blocked["reason"]
    assert "Upload screen" in blocked["next_step"] and "press Train" in blocked["next_step"]
    stored = client.post(
        f"{base}/images",
        files=[("files", ("a.jpg", jpeg_bytes(), "image/jpeg"))],
        headers=owner,
    )
    assert stored.status_code in (200, 201), stored.text
    blocked = client.get(f"{base}/train", headers=owner).json()["blocked"]
    assert blocked["reason"] == "The project has no tagged images yet: its one photo has no tag."
    assert "Tag photos in the gallery" in blocked["next_step"]
    # Pressing anyway is refused with the same words, and nothing is queued.
    refused = client.post(f"{base}/train", headers=owner)
    assert_problem(refused, 422)
    assert refused.json()["detail"] == f"{blocked['reason']} {blocked['next_step']}"
    assert jobs_env.messages() == []
    # The tagged project can train: nothing blocks it.
    assert client.get(f"{jobs_env.base}/train", headers=owner).json()["blocked"] is None
