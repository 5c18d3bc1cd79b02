"""Fetching the official archives when the raw folder is missing, against a local HTTP server."""

from __future__ import annotations

import functools
import hashlib
import http.server
import json
import os
import shutil
import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

from grip_lightning.prep import apolloscape
from grip_lightning.prep.download import ARCHIVES
from grip_lightning.prep.errors import PrepareError

ZIPS = ("prediction_train.zip", "prediction_test.zip")


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, format, *args):  # noqa: A002 - the stdlib's name
        pass


@pytest.fixture
def serve() -> Iterator:
    """``serve(folder)`` -> base URL of an HTTP server on 127.0.0.1 serving ``folder``."""
    servers = []

    def start(folder: Path) -> str:
        handler = functools.partial(_QuietHandler, directory=str(folder))
        server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        threading.Thread(target=server.serve_forever, args=(0.05,), daemon=True).start()
        servers.append(server)
        return f"http://127.0.0.1:{server.server_address[1]}/"

    yield start
    for server in servers:
        server.shutdown()
        server.server_close()


@pytest.fixture
def zip_dir(apollo_raw: Path, tmp_path: Path) -> Path:
    """A folder holding copies of the two real archives."""
    d = tmp_path / "www"
    d.mkdir()
    for name in ZIPS:
        if not (apollo_raw / name).is_file():
            pytest.skip(f"{apollo_raw / name} not found")
        shutil.copyfile(apollo_raw / name, d / name)
    return d


def closed_url() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"http://127.0.0.1:{port}/"


def sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def leftovers(folder: Path) -> list[str]:
    return sorted(n for n in os.listdir(folder) if n.startswith("."))


def test_shared_archives_have_the_official_checksums(apollo_raw):
    for name in ZIPS:
        assert sha(apollo_raw / name) == ARCHIVES[name]


def test_download_extract_and_prepare_match_the_shared_folder(
    zip_dir, serve, tmp_path, prepared_apollo, apollo_raw
):
    url = serve(zip_dir)
    raw = tmp_path / "raw_missing"
    m = apolloscape.prepare(raw, tmp_path / "out", url=url, progress=False)
    # the extracted files are the shared raw files, byte for byte
    got = sorted(p.relative_to(raw).as_posix() for p in raw.rglob("*.txt"))
    want = sorted(p.relative_to(apollo_raw).as_posix() for p in apollo_raw.rglob("*.txt"))
    assert got == want and len(got) == 54
    for rel in got:
        assert sha(raw / rel) == sha(apollo_raw / rel), rel
    # and prepare the same scenes (same fingerprint: the raw path is not part of it)
    ref = json.loads((prepared_apollo / "manifest.json").read_text())
    assert m["splits"] == ref["splits"]
    assert {s: c["scenes"] for s, c in m["splits"].items()}["submit"] == 415
    assert m["fingerprint"] == ref["fingerprint"]
    assert m["files"] == ref["files"]
    assert leftovers(tmp_path) == [], "download temp folder left behind"
    # raw now exists: no second download (the server is gone)
    again = apolloscape.prepare(raw, tmp_path / "out", url=closed_url(), progress=False)
    assert again["skipped"] is True


def test_download_fills_an_incomplete_raw_folder(zip_dir, serve, tmp_path):
    raw = tmp_path / "raw"
    (raw / "prediction_test").mkdir(parents=True)
    (raw / "notes.txt").write_text("mine\n")
    own_test = raw / apolloscape.TEST_FILE
    own_test.write_text("kept as it was\n")
    with pytest.raises(PrepareError, match=r"prediction_test\.txt:1: expected 10"):
        # the folder's own (bad) test file is kept, not overwritten by the download
        apolloscape.prepare(raw, tmp_path / "out", url=serve(zip_dir), progress=False)
    assert len(list((raw / "prediction_train").glob("*.txt"))) == 53
    assert own_test.read_text() == "kept as it was\n"
    assert (raw / "notes.txt").read_text() == "mine\n"
    assert leftovers(tmp_path) == []
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("bad", ZIPS)
def test_corrupted_archive_fails_checksum_and_creates_no_raw(bad, zip_dir, serve, tmp_path):
    p = zip_dir / bad
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0xFF
    p.write_bytes(bytes(data))
    raw = tmp_path / "raw_missing"
    with pytest.raises(PrepareError, match="checksum mismatch") as e:
        apolloscape.prepare(raw, tmp_path / "out", url=serve(zip_dir), progress=False)
    assert bad in str(e.value) and ARCHIVES[bad] in str(e.value)
    assert not raw.exists(), "a failed download left a raw folder"
    assert not (tmp_path / "out").exists()
    assert leftovers(tmp_path) == []


def _assert_offline_message(msg: str, raw: Path, url: str) -> None:
    assert f"raw folder {raw}" in msg and url in msg
    for where in (f"{raw}/prediction_train/result_*_frame.txt", "prediction_train.zip",
                  f"{raw}/prediction_test/prediction_test.txt", "prediction_test.zip", "--raw"):
        assert where in msg, (where, msg)


def test_unreachable_url_gives_the_offline_message(tmp_path):
    raw = tmp_path / "raw_missing"
    url = closed_url()
    with pytest.raises(PrepareError) as e:
        apolloscape.prepare(raw, tmp_path / "out", url=url, progress=False)
    _assert_offline_message(str(e.value), raw, url)
    assert not raw.exists() and leftovers(tmp_path) == []


def test_missing_archive_on_the_server_gives_the_offline_message(zip_dir, serve, tmp_path):
    (zip_dir / "prediction_test.zip").unlink()  # 404 for the second archive
    raw = tmp_path / "raw_missing"
    url = serve(zip_dir)
    with pytest.raises(PrepareError) as e:
        apolloscape.prepare(raw, tmp_path / "out", url=url, progress=False)
    _assert_offline_message(str(e.value), raw, url)
    assert not raw.exists() and leftovers(tmp_path) == []


def test_cli_takes_the_url_from_the_environment(tmp_path, monkeypatch, capsys):
    from grip_lightning.cli.main import main

    url = closed_url()
    monkeypatch.setenv("GRIP_APOLLO_URL", url)
    raw = tmp_path / "raw_missing"
    out = tmp_path / "out"
    assert main(["prepare", "apolloscape", "--raw", str(raw), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("grip: error: ") and "\n" not in err
    _assert_offline_message(err, raw, url)
    assert not out.exists() and not raw.exists()
