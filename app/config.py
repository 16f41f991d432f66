"""The service's one settings object, from ``SEAGRASS_*`` environment variables or ``.env``.

The API (``create_app``, default ``get_settings()``), the CLI and the worker processes
read this one class: files and database, the web service and accounts, the job queue
and workers, training switches and the REST inference endpoints. Each field is the
variable of its name upper-cased behind the prefix (``broker_url`` is
``SEAGRASS_BROKER_URL``).

Only a process's entry point calls ``get_settings()``; the rest is handed that one
object (views: ``SettingsDep``; job runners: ``handle.settings``), so an app made with
``create_app(settings)`` never mixes in the environment.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Any, Literal
from urllib.parse import urlsplit

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from ml.grid import MAX_GRID

# Host names a link can carry that lead back to the machine that opens it ("0.0.0.0"
# and "::" listen everywhere but are no address to visit).
_LOCAL_HOSTS = frozenset({"", "localhost", "0.0.0.0", "::", "::1"})

MB = 1024 * 1024
DEFAULT_DATA_DIR = Path("./data")


def _fill_from_data_dir(values: Any, defaults: dict[str, str]) -> Any:
    """Give each unset field in ``defaults`` its place under ``data_dir``.

    ``defaults`` maps a field to a name inside the data folder; ``database_url`` becomes
    a SQLite URL of that file. Runs on the raw settings (environment and arguments
    merged), so the fields keep plain types and one ``SEAGRASS_DATA_DIR`` moves a whole
    installation: database, files, broker queue, weights, secret key.
    """
    if not isinstance(values, dict):
        return values
    data_dir = Path(values.get("data_dir") or DEFAULT_DATA_DIR)
    for field, name in defaults.items():
        if values.get(field) in (None, ""):
            path = data_dir / name
            values[field] = f"sqlite:///{path}" if field == "database_url" else path
    return values


class Settings(BaseSettings):
    # Frozen, so that one object can key caches (the queue client per settings); make a
    # changed copy with ``model_copy(update=...)``.
    model_config = SettingsConfigDict(
        env_prefix="SEAGRASS_", env_file=".env", extra="ignore", frozen=True
    )

    # ------------------------------------------------------------ files and database
    # Everything an installation keeps on disk lives here unless a setting below moves it.
    data_dir: Path = DEFAULT_DATA_DIR
    # Default: SQLite in <data_dir>/seagrass.db.
    database_url: str = ""
    # Default: <data_dir>/files.
    storage_dir: Path = DEFAULT_DATA_DIR / "files"
    # Sync the folder after each stored file's rename, so that it survives a power cut
    # as soon as its upload is answered; off only where losing the last few is fine.
    storage_fsync_directories: bool = True
    # Empty: files live in the local folder storage_dir. ``s3://bucket/prefix``: in an
    # S3-compatible bucket, so that API and workers on different machines share them.
    # Endpoint, region and credentials left empty follow boto3's own lookup (AWS_*
    # variables such as AWS_ENDPOINT_URL, ~/.aws, an instance role).
    storage_url: str = ""
    s3_endpoint_url: str = ""
    s3_region: str = ""
    s3_access_key_id: str = ""
    s3_secret_access_key: str = ""
    # Multipart part size of S3 writes (S3 needs at least 5 MiB).
    s3_part_size: int = Field(default=8 * MB, ge=5 * MB)
    # A job's scratch folders (training data, downloaded bundles); empty: beside the
    # local store, or the system temp folder with an S3 store. Each job cleans its own.
    scratch_dir: Path | None = None
    # Database connections per API process. Sync routes run on a thread pool of 40
    # (anyio's default) and each holds one connection, so pool + overflow = 40 keeps
    # them from waiting; with several API processes on PostgreSQL, keep the sum of
    # theirs (and the workers') under the server's max_connections. A request that
    # still waits longer than the timeout answers 503 with Retry-After.
    db_pool_size: int = Field(default=10, ge=1)
    db_max_overflow: int = Field(default=30, ge=0)
    db_pool_timeout_s: float = Field(default=10.0, gt=0)

    # ------------------------------------------------------------ web service
    host: str = "127.0.0.1"
    port: int = 8000
    # API processes `seagrass serve` runs on its one port (uvicorn's workers); one that
    # dies is started again while the others go on answering.
    api_processes: int = Field(default=1, ge=1, le=64)
    # Public base URL used in links the service prints (login links); empty = http://host:port.
    public_url: str = ""
    # Signs CSRF tokens. Without one set, a random key per process is used, which logs
    # everyone out on restart; set SEAGRASS_SECRET_KEY in production.
    secret_key: str = ""
    frontend_dir: Path | None = None
    log_level: str = "INFO"
    # Per-file and per-request upload limits, checked as bytes arrive.
    max_upload_bytes: int = Field(default=200 * MB, gt=0)
    max_request_bytes: int = Field(default=2048 * MB, gt=0)
    # Every other request body (JSON) is refused with 413 past this size.
    max_body_bytes: int = Field(default=16 * MB, gt=0)
    max_image_pixels: int = Field(default=150_000_000, gt=0)
    page_limit_max: int = Field(default=500, gt=0)
    # Decoded image memory the whole process may use at once (uploads' checks,
    # thumbnails and display images, synchronous predictions); work past it waits, up
    # to image_memory_waiters requests for image_memory_wait_s, then gets 503.
    image_memory_mb: int = Field(default=1024, ge=16)
    image_memory_waiters: int = Field(default=16, ge=0)
    image_memory_wait_s: float = Field(default=20.0, gt=0)
    # Open job event streams (GET .../jobs/events) per user; they hold no database
    # connection, but each is a socket and a task.
    event_streams_per_user: int = Field(default=8, ge=1)

    # ------------------------------------------------------------ uploads in progress
    # Image uploads and zip imports streaming in at once, per user and in all (per API
    # process): past these a request answers 429 (the user's own cap) or 503 (the
    # server's), with Retry-After, before any of its body is read. A body streaming in
    # holds no database connection, only a socket. The web UI sends two batches at a
    # time per upload screen, so four per user leaves room for two screens.
    uploads_per_user: int = Field(default=4, ge=1)
    uploads_max_concurrent: int = Field(default=16, ge=1)
    # An upload whose body brings fewer than upload_min_bytes_per_s bytes a second in
    # any stretch of upload_stall_timeout_s seconds of waiting for it is cut off with
    # 408; the files it delivered in full are kept.
    upload_stall_timeout_s: float = Field(default=30.0, gt=0)
    upload_min_bytes_per_s: int = Field(default=1024, ge=0)

    # ------------------------------------------------------------ accounts
    # Login sessions and one-time login links.
    session_days: int = Field(default=14, gt=0)
    login_link_minutes: int = Field(default=60 * 24, gt=0)
    # Failed logins per (email, client address): a burst, then a steady rate (0 = no
    # limit). Guessing passwords stays slow; a mistyped one is no trouble, and one
    # address hammering an account does not lock its owner out elsewhere.
    login_failures_burst: int = Field(default=10, ge=1)
    login_failures_per_minute: float = Field(default=5.0, ge=0)
    # Failed logins per email from all addresses together (guessing spread over many
    # addresses): a larger burst, refilled no faster than one address may guess.
    login_account_failures_burst: int = Field(default=50, ge=1)
    login_account_failures_per_minute: float = Field(default=5.0, ge=0)
    # ---- who may do what (one block: accounts are made by site admins only)
    # "allowed": site admins and the users they allow (PATCH /users/{id}
    # may_create_projects); "everyone": any signed-in user. A project's creator is its
    # admin, so this also decides who may run a project of their own.
    project_creators: Literal["allowed", "everyone"] = "allowed"
    # Inviting a person who has no account makes one. Site admins always may; project
    # admins only when this is on.
    project_admins_may_invite: bool = False
    # People in one project (members and pending accounts together).
    project_members_max: int = Field(default=500, ge=1, le=100_000)
    # While an account's failures from all addresses are spent, an address may still try
    # its password if it has not failed on that account for this long: the owner gets in
    # from a clean address and each guessing address is slowed to one try per window.
    login_quiet_minutes: float = Field(default=15.0, gt=0)
    # Live (unrevoked, unexpired) API tokens one user may hold; revoke one to make another.
    api_tokens_per_user: int = Field(default=20, ge=1, le=1000)
    # Cookies always get the Secure flag when set; without it they get it when the
    # public URL is https or a trusted proxy says the request came over https.
    cookie_secure: bool = False
    # Addresses of reverse proxies whose X-Forwarded-For / X-Forwarded-Proto headers
    # are believed (comma-separated IPs or networks; "*" trusts everyone). Empty: the
    # headers are ignored and the client address is the socket's.
    trusted_proxies: str = ""
    # A map tile URL template ({z}/{x}/{y}, e.g. an OpenStreetMap tile server) drawn
    # under the cover report's map; its origin is allowed as an image source. Empty:
    # the map is drawn without tiles, as offline installations need.
    map_tile_url: str = Field(default="", max_length=500, pattern=r"^(https?://[^/\s]+/\S*)?$")

    # ------------------------------------------------------------ job queue and workers
    # Empty: the embedded broker (see app.queue); ``redis://...`` for separate workers.
    broker_url: str = ""
    # Where the embedded broker keeps its message files when no broker URL is set
    # (default <data_dir>/broker, so two installations never share a queue).
    broker_dir: Path = DEFAULT_DATA_DIR / "broker"
    # Seconds to wait for the broker before answering 503.
    broker_connect_timeout_s: float = 2.0
    # How often the embedded (polling) broker looks for new messages.
    broker_poll_interval_s: float = 0.05
    # Time limits of the longest task; the visibility timeout is set above the hard one.
    task_soft_time_limit_s: int = 6 * 3600
    task_time_limit_s: int = 6 * 3600 + 300
    # Heartbeats from running jobs, and when the reaper calls a job dead.
    job_heartbeat_s: float = 5.0
    job_stale_after_s: float = 90.0
    reaper_interval_s: float = 30.0
    # A job re-delivered after its worker died is retried at most this many times.
    job_max_attempts: int = 2
    # Torch threads per worker process and for the API process (0: leave torch's default).
    worker_torch_threads: int = 0
    api_torch_threads: int = 0
    # `seagrass serve` starts a worker subprocess beside the API: "auto" does so only
    # with the embedded broker (with Redis, workers are usually run on their own).
    embedded_worker: Literal["auto", "always", "never"] = "auto"
    embedded_worker_concurrency: int = 1
    # The embedded worker's CPU niceness (0-19): its training and batch predictions
    # yield the CPU to the API's requests on a machine they share.
    embedded_worker_niceness: int = Field(default=10, ge=0, le=19)
    # How often each worker says which queues it serves (GET /api/v1/capabilities); a
    # worker is counted live for three of these after its last word.
    worker_heartbeat_s: float = Field(default=10.0, gt=0)

    # ------------------------------------------------------------ training and weights
    # A project's first trained model becomes active and predicts every image.
    auto_promote_first_model: bool = True
    # CLIP for pseudo-labelling when no weights are installed under <data_dir>/weights
    # (`seagrass weights`): an open_clip model name (or config JSON) and an open_clip tag
    # such as "openai" (needs the internet or its cache) or a local checkpoint file.
    clip_model: str = "ViT-B-32"
    clip_pretrained: str = "openai"
    # Where a `seagrass weights fetch` downloads from instead of the publishers' own
    # servers (a lab's mirror holding the same file names); empty = the publishers.
    weights_mirror: str = ""

    # ------------------------------------------------------------ REST inference
    # Token bucket per user (all their API tokens and browser sessions together): the
    # sustained rate and how many requests may arrive at once after a quiet spell. 0
    # disables the limit.
    predict_rate_per_minute: float = Field(default=120.0, ge=0)
    predict_rate_burst: int = Field(default=10, ge=1)
    # Requests of one user (whichever token) being served at the same time, and of
    # everyone together (so inference cannot take every API thread); more answer 429.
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
    predict_max_grid: int = Field(default=MAX_GRID, ge=1)
    # Batch jobs: files per upload request, and how long results stay fetchable.
    predict_batch_max_images: int = Field(default=1000, ge=1)
    predict_results_ttl_s: int = Field(default=7 * 24 * 3600, gt=0)

    # ------------------------------------------------------------ webhooks
    # Project admins register URLs that are told of events (app.webhooks); at most
    # this many per project.
    webhook_max_per_project: int = Field(default=10, ge=1, le=100)
    # One delivery attempt's time limit; a slower receiver counts as a failure.
    webhook_timeout_s: float = Field(default=5.0, gt=0, le=60)
    # Attempts per delivery, the first retry's wait (doubled on each further one) and
    # the longest wait between attempts.
    webhook_max_attempts: int = Field(default=5, ge=1, le=20)
    webhook_retry_base_s: float = Field(default=10.0, gt=0)
    webhook_retry_max_s: float = Field(default=600.0, gt=0)
    # Deliveries that failed every attempt, one after another, before a hook is paused.
    webhook_pause_after_failures: int = Field(default=5, ge=1)
    # Deliveries kept in each hook's log (older ones are removed).
    webhook_deliveries_kept: int = Field(default=50, ge=1, le=1000)
    # An event raised while its job is still finishing waits this long between looks.
    webhook_job_poll_s: float = Field(default=2.0, gt=0)

    @model_validator(mode="before")
    @classmethod
    def _paths_under_data_dir(cls, values: Any) -> Any:
        return _fill_from_data_dir(
            values, {"database_url": "seagrass.db", "storage_dir": "files", "broker_dir": "broker"}
        )

    @model_validator(mode="after")
    def _check_limits(self) -> Settings:
        if self.task_soft_time_limit_s > self.task_time_limit_s:
            raise ValueError(
                "SEAGRASS_TASK_SOFT_TIME_LIMIT_S must not exceed SEAGRASS_TASK_TIME_LIMIT_S"
            )
        if self.job_stale_after_s <= 2 * self.job_heartbeat_s:
            raise ValueError(
                "SEAGRASS_JOB_STALE_AFTER_S must be more than twice SEAGRASS_JOB_HEARTBEAT_S"
            )
        return self

    @property
    def weights_dir(self) -> Path:
        """Installed model weights (CLIP, ImageNet ResNet-18): see app.installation."""
        return self.data_dir / "weights"

    @property
    def secret_key_file(self) -> Path:
        return self.data_dir / "secret_key"

    @field_validator("storage_url")
    @classmethod
    def _check_storage_url(cls, value: str) -> str:
        if value and not value.startswith("s3://"):
            raise ValueError(
                "SEAGRASS_STORAGE_URL must be empty (local folder) or s3://bucket/prefix"
            )
        return value

    def base_url(self) -> str:
        return self.public_url.rstrip("/") or f"http://{self.host}:{self.port}"

    def local_links_warning(self) -> str | None:
        """What to tell whoever hands out a link when the links this service makes
        (invitations, sign-in links, webhook messages) name the server itself, so they
        open for nobody else; None when they name an address others can reach."""
        base = self.base_url()
        host = urlsplit(base).hostname or ""
        if host not in _LOCAL_HOSTS and not host.startswith("127."):
            return None
        return (
            f"Links start with {base}, which opens only on the server itself: set "
            "SEAGRASS_PUBLIC_URL to the address people reach the service at (for "
            "example https://seagrass.example.org) and restart it"
        )


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    return Settings()
