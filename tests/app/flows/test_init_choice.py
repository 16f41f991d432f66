"""Where a training job's weights start, for each ``init`` and backbone: the active model
only when it is the same network, ImageNet weights where the backbone ships them, the
project's SimCLR encoder of that backbone, else random."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.flows.training import _init_from
from app.flows.training_data import JobInputError
from app.jobs.models import Job
from tests.app.conftest import Api
from tests.support.factories import add_model_version, make_project

EFFNET, RESNET = "efficientnet_lite0", "resnet18"


def test_each_init_for_each_backbone(api: Api, tmp_path: Path) -> None:
    store = api.app.state.storage
    with api.app.state.sessionmaker() as session:
        survey = make_project(session, store, tmp_path, images=2, name="Init")
        job = Job(project_id=survey.project_id, kind="train_seafeats", state="running", inputs={})
        session.add(job)
        session.commit()

        def start(init: str, backbone: str) -> tuple[str, int | None, str]:
            return _init_from(session, store, job, init, backbone, tmp_path)

        # A fresh project: ImageNet weights for EfficientNet-Lite0, random for ResNet-18.
        assert start("active", EFFNET)[:2] == ("imagenet", None)
        assert "no active seafeats model" in start("active", EFFNET)[2]
        assert start("auto", RESNET)[0] == "random"
        with pytest.raises(JobInputError, match=f"pretrain_simclr job of backbone {EFFNET}"):
            start("simclr", EFFNET)
        # A version from before backbones were recorded is a ResNet-18: fine-tuned only
        # by a ResNet-18 job.
        old = add_model_version(session, store, tmp_path, survey.project_id, status="active")
        init, parent, how = start("active", EFFNET)
        assert (init, parent) == ("imagenet", None)
        assert f"the active seafeats model is a {RESNET}, not {EFFNET}" in how
        init, parent, how = start("active", RESNET)
        assert parent == old.id and Path(init).is_file() and how == f"model version {old.id}"
        # A SimCLR encoder is used for its own backbone only.
        encoder = Job(
            project_id=survey.project_id,
            kind="pretrain_simclr",
            state="succeeded",
            inputs={},
            result={"encoder_key": old.file_key, "backbone": RESNET},
        )
        session.add(encoder)
        session.commit()
        assert start("auto", RESNET)[2] == f"simclr job {encoder.id}"
        assert start("auto", EFFNET)[0] == "imagenet"
        with pytest.raises(JobInputError, match=f"backbone {EFFNET}"):
            start("simclr", EFFNET)
