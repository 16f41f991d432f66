"""One settings object for the service; one data folder holds an installation."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from app.config import Settings, get_settings
from app.queue import celery_config, embedded_folders

# Each module that once kept settings of its own (the queue and its workers, training
# switches, the REST inference endpoints) now reads these fields of ``Settings``,
# under the same environment variables as before.
MOVED_VARIABLES = {
    "SEAGRASS_BROKER_URL": ("broker_url", "redis://queue.lab:6379/0"),
    "SEAGRASS_BROKER_CONNECT_TIMEOUT_S": ("broker_connect_timeout_s", 3.5),
    "SEAGRASS_WORKER_TORCH_THREADS": ("worker_torch_threads", 3),
    "SEAGRASS_API_TORCH_THREADS": ("api_torch_threads", 2),
    "SEAGRASS_EMBEDDED_WORKER": ("embedded_worker", "never"),
    "SEAGRASS_WORKER_HEARTBEAT_S": ("worker_heartbeat_s", 4.0),
    "SEAGRASS_AUTO_PROMOTE_FIRST_MODEL": ("auto_promote_first_model", False),
    "SEAGRASS_CLIP_MODEL": ("clip_model", "ViT-B-16"),
    "SEAGRASS_PREDICT_RATE_PER_MINUTE": ("predict_rate_per_minute", 30.0),
    "SEAGRASS_PREDICT_MAX_BYTES": ("predict_max_bytes", 1024),
    "SEAGRASS_PREDICT_PRECISION": ("predict_precision", "bf16"),
    "SEAGRASS_PREDICT_RESULTS_TTL_S": ("predict_results_ttl_s", 60),
}


def test_everything_defaults_under_the_data_folder(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path)
    assert settings.database_url == f"sqlite:///{tmp_path / 'seagrass.db'}"
    assert settings.storage_dir == tmp_path / "files"
    assert settings.weights_dir == tmp_path / "weights"
    assert settings.secret_key_file == tmp_path / "secret_key"
    assert settings.broker_dir == tmp_path / "broker"
    assert embedded_folders(settings)["messages"] == (tmp_path / "broker" / "messages").resolve()


def test_the_environment_moves_a_whole_installation(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Two installations on one machine must never read each other's queue.
    monkeypatch.setenv("SEAGRASS_DATA_DIR", str(tmp_path / "one"))
    one = Settings()
    assert (one.storage_dir, one.broker_dir) == (
        tmp_path / "one" / "files",
        tmp_path / "one" / "broker",
    )
    monkeypatch.setenv("SEAGRASS_DATA_DIR", str(tmp_path / "two"))
    assert Settings().broker_dir == tmp_path / "two" / "broker"


def test_explicit_paths_win(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SEAGRASS_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("SEAGRASS_BROKER_DIR", str(tmp_path / "queue"))
    monkeypatch.setenv("SEAGRASS_DATABASE_URL", "postgresql+psycopg://db/seagrass")
    settings = Settings(storage_dir=tmp_path / "store")
    assert settings.broker_dir == tmp_path / "queue"
    assert settings.database_url == "postgresql+psycopg://db/seagrass"
    assert settings.storage_dir == tmp_path / "store"
    assert settings.weights_dir == tmp_path / "data" / "weights"


def test_every_variable_keeps_its_name(monkeypatch: pytest.MonkeyPatch) -> None:
    for variable, (_, value) in MOVED_VARIABLES.items():
        monkeypatch.setenv(variable, str(value))
    settings = Settings()
    for variable, (field, value) in MOVED_VARIABLES.items():
        assert getattr(settings, field) == value, variable
    # The queue client and the worker build their Celery configuration from it.
    conf = celery_config(settings)
    assert conf["broker_url"] == "redis://queue.lab:6379/0"
    assert conf["broker_connection_timeout"] == 3.5


def test_the_service_has_one_settings_object(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SEAGRASS_BROKER_URL", "redis://queue.lab:6379/1")
    get_settings.cache_clear()
    try:
        settings = get_settings()
        assert get_settings() is settings
        assert settings.broker_url == "redis://queue.lab:6379/1"
    finally:
        get_settings.cache_clear()
    # Frozen: a changed copy is a new object (caches such as the queue client key on it).
    with pytest.raises(ValidationError):
        settings.broker_url = ""  # type: ignore[misc]
    assert settings.model_copy(update={"broker_url": ""}).broker_url == ""
