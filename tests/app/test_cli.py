"""The service CLI: db upgrade/current/downgrade, create-user, first-start admin."""

from __future__ import annotations

import io
from pathlib import Path

import pytest

from app import cli
from app.config import get_settings


@pytest.fixture
def cli_database(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    url = f"sqlite:///{tmp_path / 'cli.db'}"
    monkeypatch.setenv("SEAGRASS_DATABASE_URL", url)
    monkeypatch.chdir(tmp_path)  # migrations must be found from any working directory
    get_settings.cache_clear()
    yield url
    get_settings.cache_clear()


def test_db_commands(cli_database: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["db", "current"]) == 0
    assert "(empty)" in capsys.readouterr().out
    assert cli.main(["db", "upgrade"]) == 0
    assert "up to date" in capsys.readouterr().out
    assert cli.main(["db", "downgrade", "base"]) == 0
    assert "(empty)" in capsys.readouterr().out


def test_create_user_and_duplicate(
    cli_database: str, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr("sys.stdin", io.StringIO("long enough password\n"))
    assert (
        cli.main(["create-user", "--email", "Ann@Example.org", "--password-stdin", "--admin"]) == 0
    )
    assert "ann@example.org (site admin)" in capsys.readouterr().out
    monkeypatch.setattr("sys.stdin", io.StringIO("another password\n"))
    assert cli.main(["create-user", "--email", "ann@example.org", "--password-stdin"]) == 1
    assert "already exists" in capsys.readouterr().err
    assert cli.main(["create-user", "--email", "bob@example.org", "--password", "short"]) == 1
    assert "at least 8" in capsys.readouterr().err
    args = ["create-user", "--email", "cy@example.org", "--password", "long enough 1"]
    assert cli.main([*args, "--may-create-projects"]) == 0
    assert "cy@example.org (may create projects)" in capsys.readouterr().out


def test_first_start_creates_admin_once(cli_database: str) -> None:
    from app import migrate

    migrate.upgrade(cli_database)
    link = cli._first_start_admin(cli_database, "http://127.0.0.1:9999")
    assert link is not None and link.startswith(
        "http://127.0.0.1:9999/api/v1/auth/login-link?token="
    )
    assert cli._first_start_admin(cli_database, "http://127.0.0.1:9999") is None


def test_locked_out_admin_gets_a_fresh_link(
    cli_database: str, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # The first admin spent its link and has no password: the server's owner prints
    # another (create-user refuses the existing email).
    from app import migrate

    migrate.upgrade(cli_database)
    assert cli._first_start_admin(cli_database, "http://127.0.0.1:9999") is not None
    monkeypatch.setenv("SEAGRASS_PUBLIC_URL", "https://seagrass.example.org")
    get_settings.cache_clear()
    assert cli.main(["login-link", "--email", "admin@localhost"]) == 0
    link = capsys.readouterr().out.strip()
    assert link.startswith("https://seagrass.example.org/api/v1/auth/login-link?token=")
    assert cli.main(["login-link", "--email", "nobody@example.org"]) == 1
    assert "no user" in capsys.readouterr().err


def test_parser_lists_service_and_ml_commands() -> None:
    parser = cli.build_parser()
    help_text = parser.format_help()
    for command in ["serve", "db", "create-user", "predict", "train"]:
        assert command in help_text
    # Each service module with a ``register`` is mounted (imported by name, none skipped).
    for command in ["import", "worker", "weights"]:
        assert f"\n    {command} " in help_text, command
    app_dir = Path(cli.__file__).parent
    registering = [p for p in app_dir.rglob("*.py") if "\ndef register(" in p.read_text()]
    assert len(registering) == len(cli.SERVICE_COMMANDS)


def test_serve_refuses_fewer_than_one_api_process(
    cli_database: str, capsys: pytest.CaptureFixture[str]
) -> None:
    for bad in ("0", "-3"):
        assert cli.main(["serve", "--workers", bad, "--port", "1"]) == 2
        assert "--workers must be at least 1" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["serve", "--workers", "two"])
    assert "invalid int value" in capsys.readouterr().err


def test_serve_without_migrating_refuses_an_old_schema(
    cli_database: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["serve", "--no-migrate", "--port", "1"]) == 1
    err = capsys.readouterr().err
    assert "database is at revision (empty)" in err and "seagrass db upgrade" in err


def test_serve_warns_when_links_would_open_only_on_the_server(
    capsys: pytest.CaptureFixture[str],
) -> None:
    local = get_settings().model_copy(update={"public_url": "", "host": "0.0.0.0"})
    cli._announce(local, "http://0.0.0.0:8000")
    out = capsys.readouterr()
    assert "Seagrass service at http://0.0.0.0:8000/" in out.out
    assert "only on the server itself" in out.err and "SEAGRASS_PUBLIC_URL" in out.err
    public = local.model_copy(update={"public_url": "https://seagrass.example.org"})
    cli._announce(public, public.base_url())
    out = capsys.readouterr()
    assert "https://seagrass.example.org/" in out.out and out.err == ""
