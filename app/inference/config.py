"""Settings of the REST inference endpoints (``SEAGRASS_PREDICT_*``).

Kept beside the inference code (like ``app.queue.QueueSettings``) so the service core's
Settings stay small; ``create_app`` callers and tests may put an ``InferenceSettings``
on ``app.state.inference_settings`` before the first request.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

MB = 1024 * 1024


class InferenceSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="SEAGRASS_", env_file=".env", extra="ignore")

    # Token bucket per API token (or per browser session's user): the sustained rate and
    # how many requests may arrive at once after a quiet spell. 0 disables the limit.
    predict_rate_per_minute: float = Field(default=120.0, ge=0)
    predict_rate_burst: int = Field(default=10, ge=1)
    # Requests of one token being served at the same time, and of everyone together
    # (so inference cannot take every API thread); more answer 429 at once.
    predict_max_concurrent_per_token: int = Field(default=2, ge=1)
    predict_max_concurrent: int = Field(default=4, ge=1)
    # Torch intra-op threads for the API process's inference (0: leave torch's default,
    # or SEAGRASS_API_TORCH_THREADS when that is set). Set it below the core count when
    # workers share the machine: two torch processes on the same cores slow each other.
    predict_torch_threads: int = Field(default=0, ge=0)
    # Loaded Predictors kept (keyed by model versions, grid, device).
    predict_cache_size: int = Field(default=4, ge=1)
    predict_device: str = ""  # empty: CUDA when present, else CPU
    predict_precision: Literal["auto", "fp32", "bf16"] = "auto"
    predict_compile: bool = False
    # Input size per patch: 0 uses each bundle's own, -1 runs at native resolution.
    predict_patch_size: int = Field(default=0, ge=-1)
    # One synchronous request's body, and the largest grid a caller may ask for.
    predict_max_bytes: int = Field(default=64 * MB, gt=0)
    predict_max_grid: int = Field(default=64, ge=1)
    # Batch jobs: files per upload request, and how long results stay fetchable.
    predict_batch_max_images: int = Field(default=1000, ge=1)
    predict_results_ttl_s: int = Field(default=7 * 24 * 3600, gt=0)
