"""``seagrass backup`` and ``seagrass restore`` from the command line, with the
installation named by SEAGRASS_DATA_DIR as an operator would run them."""

from __future__ import annotations

import io
from pathlib import Path

import pytest

from app import cli
from app.config import Settings, get_settings
from tests.app.backup.conftest import assert_same_installation


def _use_data_dir(monkeypatch: pytest.MonkeyPatch, data_dir: Path) -> Settings:
    monkeypatch.setenv("SEAGRASS_DATA_DIR", str(data_dir))
    get_settings.cache_clear()
    return get_settings()


def test_backup_list_verify_and_restore(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    source = _use_data_dir(monkeypatch, tmp_path / "lab")
    monkeypatch.setattr("sys.stdin", io.StringIO("long enough password\n"))
    assert cli.main(["create-user", "--email", "ann@example.org", "--password-stdin"]) == 0
    backups = str(tmp_path / "backups")
    assert cli.main(["backup", "--to", backups]) == 0
    out = capsys.readouterr().out
    assert "Backed up snapshot" in out and "1 new files copied" not in out

    restored = _use_data_dir(monkeypatch, tmp_path / "new-laptop")
    assert cli.main(["restore", "--from", backups, "--list"]) == 0
    listed = capsys.readouterr().out.split()
    assert len(listed) > 1 and "sqlite" in listed
    assert cli.main(["restore", "--from", backups, "--verify-only"]) == 0
    assert "every checksum matches" in capsys.readouterr().out
    assert cli.main(["restore", "--from", backups]) == 0
    assert "every checksum verified" in capsys.readouterr().out
    assert_same_installation(source, restored)

    assert cli.main(["restore", "--from", backups]) == 1
    assert "already has tables" in capsys.readouterr().err
    assert cli.main(["backup", "--to", "ftp://somewhere/x"]) == 1
    assert "a folder or to s3://" in capsys.readouterr().err
    get_settings.cache_clear()
