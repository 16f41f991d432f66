"""One data folder holds an installation: database, files, broker queue, weights, secret."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.config import Settings
from app.queue import QueueSettings, embedded_folders


def test_everything_defaults_under_the_data_folder(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path)
    assert settings.database_url == f"sqlite:///{tmp_path / 'seagrass.db'}"
    assert settings.storage_dir == tmp_path / "files"
    assert settings.weights_dir == tmp_path / "weights"
    assert settings.secret_key_file == tmp_path / "secret_key"
    queue = QueueSettings(data_dir=tmp_path)
    assert queue.broker_dir == tmp_path / "broker"
    assert embedded_folders(queue)["messages"] == (tmp_path / "broker" / "messages").resolve()


def test_the_environment_moves_a_whole_installation(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Two installations on one machine must never read each other's queue.
    monkeypatch.setenv("SEAGRASS_DATA_DIR", str(tmp_path / "one"))
    assert Settings().storage_dir == tmp_path / "one" / "files"
    assert QueueSettings().broker_dir == tmp_path / "one" / "broker"
    monkeypatch.setenv("SEAGRASS_DATA_DIR", str(tmp_path / "two"))
    assert QueueSettings().broker_dir == tmp_path / "two" / "broker"


def test_explicit_paths_win(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SEAGRASS_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("SEAGRASS_BROKER_DIR", str(tmp_path / "queue"))
    monkeypatch.setenv("SEAGRASS_DATABASE_URL", "postgresql+psycopg://db/seagrass")
    assert QueueSettings().broker_dir == tmp_path / "queue"
    settings = Settings(storage_dir=tmp_path / "store")
    assert settings.database_url == "postgresql+psycopg://db/seagrass"
    assert settings.storage_dir == tmp_path / "store"
    assert settings.weights_dir == tmp_path / "data" / "weights"
