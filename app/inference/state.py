"""Per-app inference state: the loaded Predictors, the rate and concurrency limits and
the thread pool that runs predictions off the event loop (``app.state.inference``)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

from fastapi import FastAPI

from app.auth.models import User
from app.config import Settings
from app.imagebudget import lower_thread_priority
from app.inference.limits import ConcurrencyLimiter
from app.opencounts import open_counts
from app.ratelimit import RateLimiter
from app.serving.predictors import PredictorCache, PredictorConfig


@dataclass
class InferenceState:
    """Everything the inference endpoints keep between requests, one per app."""

    settings: Settings
    cache: PredictorCache
    rate: RateLimiter
    concurrency: ConcurrencyLimiter
    executor: ThreadPoolExecutor
    torch_threads: int = 0

    def close(self) -> None:
        self.executor.shutdown(wait=False, cancel_futures=True)
        self.cache.clear()


def _torch_threads(settings: Settings) -> int:
    return settings.predict_torch_threads or settings.api_torch_threads


def create_state(app: FastAPI) -> InferenceState:
    settings: Settings = app.state.settings
    threads = _torch_threads(settings)
    if threads:
        import torch

        # Torch's intra-op pool is per process: this is the API process's budget.
        torch.set_num_threads(threads)
    state = InferenceState(
        settings=settings,
        cache=PredictorCache(
            app.state.storage, PredictorConfig.of(settings), size=settings.predict_cache_size
        ),
        rate=RateLimiter(
            settings.predict_rate_per_minute,
            settings.predict_rate_burst,
            what="predictions per user",
        ),
        concurrency=ConcurrencyLimiter(
            settings.predict_max_concurrent_per_token,
            settings.predict_max_concurrent,
            open_counts(settings, "predictions"),
        ),
        # Predictions run at the decode threads' lower priority: a second of inference
        # then delays a quick request (a listing, a cell save) by little on a busy CPU.
        executor=ThreadPoolExecutor(
            max_workers=settings.predict_max_concurrent,
            thread_name_prefix="predict",
            initializer=lower_thread_priority,
        ),
        torch_threads=threads,
    )
    app.router.on_shutdown.append(state.close)
    return state


def get_state(app: FastAPI) -> InferenceState:
    """The app's inference state, made on first use (called on the event loop only)."""
    state: InferenceState | None = getattr(app.state, "inference", None)
    if state is None:
        state = create_state(app)
        app.state.inference = state
    return state


def caller_key(user: User) -> str:
    """Rate-limit and concurrency key: the user, whichever of their API tokens or
    browser sessions sends the request (more tokens do not buy more predictions)."""
    return f"user:{user.id}"
