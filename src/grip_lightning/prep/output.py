"""Writing a prepared dataset folder atomically, with a manifest that makes it idempotent.

The whole folder is built under a temporary name and renamed into place, so a failure leaves
the earlier good output untouched and never a half-written one. The manifest holds a
fingerprint of (inputs, options, code version); a rerun with the same fingerprint and intact
files does nothing. Nothing time-dependent is written, so the bytes are reproducible.

The temporary names carry the writer's PID (``.NAME.tmp-PID``, ``.NAME.old-PID``). A run that
was killed leaves them behind; the next run (:func:`clean_stale`) removes those whose process
is gone, and puts an earlier output back that a killed run had already moved aside, but never
touches the folders of a run that is still going.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from grip_lightning.prep.scenes import SCHEMA_VERSION, split_counts
from grip_lightning.util.processes import pid_alive

#: Bump when the prepared output for the same inputs and options changes.
PREP_VERSION = "3"
MANIFEST = "manifest.json"


def sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def describe_sources(paths: list[Path], root: Path) -> list[dict[str, Any]]:
    """Name (relative to ``root``), size and hash of each raw input."""
    return [
        {"name": p.relative_to(root).as_posix(), "bytes": p.stat().st_size, "sha256": sha256(p)}
        for p in paths
    ]


def fingerprint(dataset: str, options: dict[str, Any], sources: list[dict[str, Any]]) -> str:
    blob = json.dumps(
        {"schema": SCHEMA_VERSION, "prep": PREP_VERSION, "dataset": dataset,
         "options": options, "sources": sources},
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def json_load(path: str | Path) -> dict[str, Any]:
    return json.loads(Path(path).read_text())


def clean_stale(folder: Path) -> list[Path]:
    """Remove the temp folders of dead earlier writes of ``folder``; returns what was removed.

    A write killed between its two renames has moved the earlier output to ``.NAME.old-PID``
    and not yet put the new one in place: that folder is renamed back first, so no good output
    is lost. Folders of live PIDs (a concurrent run, or a reused PID) are left alone.
    """
    folder = Path(folder)
    parent = folder.parent
    if not parent.is_dir():
        return []
    pattern = re.compile(rf"\.{re.escape(folder.name)}\.(tmp|old)-(\d+)")
    stale = []
    for p in sorted(parent.iterdir()):
        m = pattern.fullmatch(p.name)
        if m and p.is_dir() and not p.is_symlink() and not pid_alive(int(m.group(2))):
            stale.append((m.group(1), p))
    removed = []
    for kind, p in stale:
        if kind == "old" and not folder.exists():
            try:
                os.rename(p, folder)
                continue
            except OSError:
                pass
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    return removed


def up_to_date(folder: Path, fp: str) -> bool:
    """True when ``folder`` holds a complete output with this fingerprint."""
    try:
        manifest = json_load(folder / MANIFEST)
    except (OSError, ValueError):
        return False
    if manifest.get("fingerprint") != fp:
        return False
    for name, info in manifest.get("files", {}).items():
        p = folder / name
        if not p.is_file() or p.stat().st_size != info["bytes"]:
            return False
    return True


def write_parquet(table: pa.Table, path: Path) -> None:
    # zstd + stable row groups: small and byte-reproducible
    pq.write_table(
        table, path, compression="zstd", compression_level=3, row_group_size=1 << 20,
        use_dictionary=["source"],  # dictionary-encoding float arrays costs time, saves little
    )


def write_dataset(
    folder: Path,
    splits: dict[str, pa.Table],
    manifest: dict[str, Any],
    fp: str,
    extra_files: dict[str, Callable[[Path], None]] | None = None,
) -> dict[str, Any]:
    """Write ``{split}.parquet`` + manifest.json into ``folder`` atomically; return manifest."""
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(folder)
    tmp = folder.parent / f".{folder.name}.tmp-{os.getpid()}"
    old = folder.parent / f".{folder.name}.old-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        files: dict[str, dict[str, Any]] = {}
        counts: dict[str, dict[str, int]] = {}
        for name, table in splits.items():
            p = tmp / f"{name}.parquet"
            write_parquet(table, p)
            files[p.name] = {"bytes": p.stat().st_size, "sha256": sha256(p)}
            counts[name] = split_counts(table)
        for name, writer in (extra_files or {}).items():
            writer(tmp / name)
            files[name] = {"bytes": (tmp / name).stat().st_size, "sha256": sha256(tmp / name)}
        full = {
            "schema_version": SCHEMA_VERSION,
            "prep_version": PREP_VERSION,
            **manifest,
            "splits": counts,
            "files": files,
            "fingerprint": fp,
        }
        (tmp / MANIFEST).write_text(json.dumps(full, indent=2, sort_keys=True) + "\n")
        if folder.exists():
            os.rename(folder, old)
        os.rename(tmp, folder)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old.exists() and not folder.exists():
            os.rename(old, folder)
        raise
    shutil.rmtree(old, ignore_errors=True)
    return full
