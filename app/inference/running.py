"""Running one prediction in the app's inference threads, and the ``POST /predict``
answer built from it (``response_body`` is the one place that shapes it)."""

from __future__ import annotations

import asyncio
import base64
import io
import logging
import time
from dataclasses import dataclass
from typing import Any

from app.errors import ProblemError
from app.inference.choice import Choice
from app.inference.state import InferenceState
from app.predictions.service import cover_summary
from app.serving.predictors import BundleRef, PredictorCache
from ml.errors import GridError, ImageError, SeagrassError

log = logging.getLogger(__name__)


@dataclass
class PredictOutcome:
    prediction: dict[str, Any]
    overlay_png: bytes | None
    seconds: float


def infer(
    cache: PredictorCache,
    refs: tuple[BundleRef, ...],
    rows: int,
    cols: int,
    data: bytes,
    name: str,
    overlay: bool,
    temperature: float = 1.0,
) -> PredictOutcome:
    """Runs in an inference thread: load (or reuse) the Predictor, decode, predict."""
    started = time.perf_counter()
    try:
        predictor = cache.get(refs, rows, cols)
        loaded = predictor.load(data)
        prediction = predictor.predict(loaded, name=name).at_temperature(temperature)
    except ImageError as exc:
        raise ProblemError(422, str(exc).removeprefix("uploaded image: ")) from None
    except GridError as exc:
        raise ProblemError(422, str(exc)) from None
    except SeagrassError as exc:
        # The reason names files on the server (a bundle's path): it goes to the log only.
        log.error("inference with model version(s) %s failed: %s", _ids(refs), exc)
        raise ProblemError(500, model_failed(refs)) from None
    png = None
    if overlay:
        from ml.overlay import render_overlay

        out = io.BytesIO()
        render_overlay(loaded.image, prediction).save(out, format="PNG", optimize=False)
        png = out.getvalue()
    return PredictOutcome(prediction.to_json(), png, time.perf_counter() - started)


def _ids(refs: tuple[BundleRef, ...]) -> str:
    return ", ".join(str(ref.version_id) for ref in refs)


def model_failed(refs: tuple[BundleRef, ...]) -> str:
    """The client's answer when a model cannot be loaded or run (the reason is logged)."""
    return (
        f"model version(s) {_ids(refs)} could not be loaded or run; retry with another "
        "model_version_id, or ask the administrator to check the server log"
    )


async def run_inference(
    state: InferenceState, chosen: Choice, data: bytes, name: str, overlay: bool
) -> PredictOutcome:
    """The prediction of the chosen models, run in the app's inference threads."""
    loop = asyncio.get_running_loop()
    return await loop.run_in_executor(
        state.executor,
        infer,
        state.cache,
        chosen.refs,
        chosen.rows,
        chosen.cols,
        data,
        name,
        overlay,
        chosen.temperature,
    )


def response_body(
    outcome: PredictOutcome, project_id: int, versions: list[dict[str, Any]], overlay: bool
) -> dict[str, Any]:
    body = dict(outcome.prediction)
    classes = list(body["classes"])
    index = {name: i for i, name in enumerate(classes)}
    body["cover"] = cover_summary([index[p["label"]] for p in body["patches"]], classes)
    body["project_id"] = project_id
    body["model_versions"] = versions
    body["inference_ms"] = round(outcome.seconds * 1000, 2)
    if overlay and outcome.overlay_png is not None:
        body["overlay_png"] = base64.b64encode(outcome.overlay_png).decode("ascii")
    return body
