"""Fetching the official ApolloScape archives when the raw folder is missing.

Each archive is streamed to a temporary file, checked against its known SHA-256 and for zip
integrity, and extracted into a temporary folder that is renamed into place: an interrupted
download never leaves a half-filled raw folder. Offline, the error says which files to put
where instead.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
import urllib.error
import urllib.request
import zipfile
from pathlib import Path

from tqdm import tqdm

from grip_lightning.prep.errors import PrepareError, os_reason

#: The official archives and their SHA-256 (as distributed by ApolloScape).
ARCHIVES = {
    "prediction_train.zip": "2e5ab017eaaff6358a9cd8ff33e7de7121d2347e5eba96652fd5fbe1691bd511",
    "prediction_test.zip": "07a0e951f4166182abdf3ad2f48483dfcfd06f8e37dd40564f958c8450560cdc",
}


def offline_help(raw: Path, url: str, reason: str) -> str:
    return (
        f"raw folder {raw} is missing and the download from {url} failed ({reason}); put the "
        f"official archives' contents there: {raw}/prediction_train/result_*_frame.txt (from "
        f"prediction_train.zip) and {raw}/prediction_test/prediction_test.txt (from "
        "prediction_test.zip), or pass --raw to a folder that has them"
    )


def _download(url: str, dest: Path, expected_sha256: str, timeout: float) -> None:
    h = hashlib.sha256()
    with urllib.request.urlopen(url, timeout=timeout) as resp, open(dest, "wb") as f:
        total = int(resp.headers.get("Content-Length") or 0) or None
        with tqdm(total=total, unit="B", unit_scale=True, desc=f"download {dest.name}") as bar:
            for chunk in iter(lambda: resp.read(1 << 20), b""):
                f.write(chunk)
                h.update(chunk)
                bar.update(len(chunk))
    if h.hexdigest() != expected_sha256:
        raise PrepareError(
            url, f"checksum mismatch: got sha256 {h.hexdigest()}, expected {expected_sha256}"
        )


def _extract(archive: Path, into: Path) -> None:
    with zipfile.ZipFile(archive) as z:
        broken = z.testzip()
        if broken is not None:
            raise PrepareError(archive, f"corrupt member {broken} in archive")
        root = into.resolve()
        for member in z.namelist():
            target = (into / member).resolve()
            if root not in target.parents and target != root:
                raise PrepareError(archive, f"unsafe path in archive: {member}")
        z.extractall(into)


def fetch_apolloscape(raw: Path, url: str, timeout: float = 60.0) -> None:
    """Download, check and extract both archives into ``raw`` (which must not exist yet)."""
    raw = Path(raw)
    base = url if url.endswith("/") else url + "/"
    try:
        raw.parent.mkdir(parents=True, exist_ok=True)
        # a fresh name of its own: never an existing folder (one of the user's) to clear
        tmp = Path(tempfile.mkdtemp(prefix=f".{raw.name}.download-{os.getpid()}-",
                                    dir=raw.parent))
    except OSError as e:
        raise PrepareError(raw, f"cannot create the raw folder ({os_reason(e)}; expected a "
                           "writable place for the download, or --raw to a folder that has "
                           "the data)") from None
    try:
        for name, digest in ARCHIVES.items():
            archive = tmp / name
            try:
                _download(base + name, archive, digest, timeout)
            except (urllib.error.URLError, OSError, ValueError) as e:
                reason = getattr(e, "reason", None) or e
                raise PrepareError(None, offline_help(raw, base + name, str(reason))) from e
            _extract(archive, tmp / "extracted")
            archive.unlink()
        extracted = tmp / "extracted"
        if not (extracted / "prediction_train").is_dir():
            raise PrepareError(base, "archives did not contain prediction_train/")
        if raw.exists():
            # an existing but incomplete folder: keep what was there, add what it lacks
            for item in extracted.iterdir():
                if not (raw / item.name).exists():
                    os.rename(item, raw / item.name)
        else:
            os.rename(extracted, raw)
    except (OSError, zipfile.BadZipFile) as e:  # a full disk while extracting, ...
        reason = os_reason(e) if isinstance(e, OSError) else str(e)
        raise PrepareError(raw, f"cannot download into it ({reason}); nothing was kept "
                           "(expected a writable folder with free space, or --raw to a folder "
                           "that has the data)") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
