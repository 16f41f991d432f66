"""Installing, fetching and finding model weights under the data folder."""

from __future__ import annotations

import hashlib
import http.server
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from app.cli import main
from app.config import Settings, get_settings
from app.installation.catalog import CATALOG, WeightKind, WeightSpec
from app.installation.download import DownloadError
from app.installation.service import WeightsMissing, clip_for_pseudo_labels, clip_weights
from app.installation.weights import MANIFEST, WeightsError, fetch, install_file, installed
from ml.clip.loader import load_clip


def _settings(tmp_path: Path) -> Settings:
    return Settings(data_dir=tmp_path / "data")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_import_resnet18_installs_a_checked_copy(tmp_path: Path, resnet18_file: Path) -> None:
    weights = _settings(tmp_path).weights_dir
    entry = install_file(
        weights, WeightKind.resnet18, resnet18_file, title="test", origin="imported"
    )
    assert entry.sha256 == _sha256(resnet18_file)
    assert entry.path(weights).read_bytes() == resnet18_file.read_bytes()
    assert installed(weights, WeightKind.resnet18) == entry
    assert resnet18_file.exists()  # imported by copy: the user's file stays


def test_a_bad_file_changes_nothing(tmp_path: Path, resnet18_file: Path) -> None:
    weights = _settings(tmp_path).weights_dir
    good = install_file(weights, WeightKind.resnet18, resnet18_file, title="t", origin="o")
    before = sorted(p.name for p in (weights / "resnet18").iterdir())
    for name, data in [("junk.pth", b"not a checkpoint"), ("empty.pth", b"")]:
        bad = tmp_path / name
        bad.write_bytes(data)
        with pytest.raises(WeightsError, match="not usable resnet18 weights"):
            install_file(weights, WeightKind.resnet18, bad, title="t", origin="o")
    # A CLIP checkpoint is no ResNet-18 either.
    truncated = tmp_path / "resnet18-truncated.pth"
    truncated.write_bytes(resnet18_file.read_bytes()[: 1 << 20])
    with pytest.raises(WeightsError):
        install_file(weights, WeightKind.resnet18, truncated, title="t", origin="o")
    with pytest.raises(WeightsError, match="no such file"):
        install_file(weights, WeightKind.resnet18, tmp_path / "missing", title="t", origin="o")
    assert installed(weights, WeightKind.resnet18) == good
    assert sorted(p.name for p in (weights / "resnet18").iterdir()) == before


def test_imported_clip_is_what_pseudo_labelling_loads(
    tmp_path: Path, tiny_clip_files: tuple[Path, Path]
) -> None:
    settings = _settings(tmp_path)
    config, checkpoint = tiny_clip_files
    assert not clip_weights(settings).available
    install_file(
        settings.weights_dir,
        WeightKind.clip,
        checkpoint,
        title="tiny",
        origin="imported",
        clip_model_config=config,
    )
    status = clip_weights(settings)
    assert status.available and status.reason is None
    model, pretrained = clip_for_pseudo_labels(settings)
    assert Path(pretrained).parent == settings.weights_dir / "clip"
    clip = load_clip(model, pretrained, device="cpu")
    assert clip.weights_id == "sha256:" + _sha256(checkpoint)


def test_missing_clip_says_how_to_add_it(tmp_path: Path) -> None:
    settings = _settings(tmp_path)
    status = clip_weights(settings)
    assert not status.available
    assert status.reason and "SeaCLIP" in status.reason
    assert status.how_to_add and "seagrass weights import" in status.how_to_add
    with pytest.raises(WeightsMissing, match="seagrass weights fetch"):
        clip_for_pseudo_labels(settings)
    # A configured local checkpoint (SEAGRASS_CLIP_PRETRAINED) still counts.
    checkpoint = tmp_path / "mine.pt"
    checkpoint.write_bytes(b"x")
    configured = settings.model_copy(update={"clip_pretrained": str(checkpoint)})
    assert clip_for_pseudo_labels(configured) == ("ViT-B-32", str(checkpoint))


class _Files(http.server.BaseHTTPRequestHandler):
    """Serves ``files`` with Range support; ``cut_after`` bytes drops the first transfer."""

    files: dict[str, bytes] = {}
    cut_after: int | None = None
    ranges: list[str] = []

    def do_GET(self) -> None:
        data = self.files.get(self.path.rsplit("/", 1)[-1])
        if data is None:
            self.send_error(404)
            return
        start = 0
        header = self.headers.get("Range")
        if header:
            type(self).ranges.append(header)
            start = int(header.removeprefix("bytes=").split("-")[0])
            if start >= len(data):
                self.send_error(416)
                return
        body = data[start:]
        self.send_response(206 if header else 200)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        cut = type(self).cut_after
        if cut is not None:
            type(self).cut_after = None
            self.wfile.write(body[:cut])
            self.wfile.flush()
            self.connection.shutdown(2)
            return
        self.wfile.write(body)

    def log_message(self, *args: object) -> None:
        pass


@pytest.fixture
def file_server() -> Iterator[tuple[str, type[_Files]]]:
    handler = type("Handler", (_Files,), {"files": {}, "cut_after": None, "ranges": []})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}", handler
    finally:
        server.shutdown()
        server.server_close()


def test_fetch_resumes_an_interrupted_download(
    tmp_path: Path, resnet18_file: Path, file_server: tuple[str, type[_Files]]
) -> None:
    base, handler = file_server
    data = resnet18_file.read_bytes()
    handler.files["resnet18.pth"] = data
    handler.cut_after = len(data) // 3
    spec = WeightSpec(
        kind=WeightKind.resnet18,
        title="ResNet-18 test",
        filename="resnet18.pth",
        url=f"{base}/resnet18.pth",
        sha256=hashlib.sha256(data).hexdigest()[:8],  # a prefix, as torchvision publishes
        size=len(data),
    )
    weights = _settings(tmp_path).weights_dir
    with pytest.raises(DownloadError, match="run it again to resume"):
        fetch(weights, spec)
    assert installed(weights, WeightKind.resnet18) is None
    assert (weights / "resnet18" / ".partial-resnet18.pth").stat().st_size == len(data) // 3
    entry = fetch(weights, spec)
    assert handler.ranges == [f"bytes={len(data) // 3}-"]
    assert entry.sha256 == hashlib.sha256(data).hexdigest()
    assert not list((weights / "resnet18").glob(".partial-*"))


def test_fetch_refuses_a_file_with_the_wrong_checksum(
    tmp_path: Path,
    file_server: tuple[str, type[_Files]],
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    base, handler = file_server
    spec = CATALOG[WeightKind.resnet18]
    handler.files[spec.filename] = b"a mirror serving the wrong file"
    monkeypatch.setenv("SEAGRASS_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("SEAGRASS_WEIGHTS_MIRROR", base)
    get_settings.cache_clear()
    try:
        assert main(["weights", "fetch", "--kind", "resnet18"]) == 1
        assert "expected f37072fd" in capsys.readouterr().err
        weights = get_settings().weights_dir
        assert installed(weights, WeightKind.resnet18) is None
        assert not list((weights / "resnet18").iterdir())  # the bad download is gone
        # Nothing listening: a clear line, not a traceback.
        monkeypatch.setenv("SEAGRASS_WEIGHTS_MIRROR", "http://127.0.0.1:9")
        get_settings.cache_clear()
        assert main(["weights", "fetch", "--kind", "resnet18"]) == 1
        assert "cannot download http://127.0.0.1:9/" in capsys.readouterr().err
    finally:
        get_settings.cache_clear()


def test_cli_imports_and_lists(
    tmp_path: Path,
    resnet18_file: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setenv("SEAGRASS_DATA_DIR", str(tmp_path / "data"))
    get_settings.cache_clear()
    try:
        assert main(["weights", "list"]) == 0
        out = capsys.readouterr().out
        assert "clip      missing" in out and "resnet18  missing" in out
        assert main(["weights", "import", "--kind", "resnet18", str(resnet18_file)]) == 0
        assert main(["weights", "import", "--kind", "clip", str(resnet18_file)]) == 1
        assert "not usable clip weights" in capsys.readouterr().err
        assert main(["weights", "list"]) == 0
        out = capsys.readouterr().out
        assert "resnet18  installed" in out and "clip      missing" in out
        assert (tmp_path / "data" / "weights" / "resnet18" / MANIFEST).is_file()
    finally:
        get_settings.cache_clear()
