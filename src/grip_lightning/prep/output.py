"""Writing a prepared dataset folder atomically, with a manifest that makes it idempotent.

The whole folder is built under a temporary name and renamed into place, so a failure leaves
the earlier good output untouched and never a half-written one. The manifest holds a
fingerprint of (inputs, options, code version); a rerun with the same fingerprint and intact
files (each file's SHA-256 checked against the manifest's) does nothing. Nothing
time-dependent is written, so the bytes are reproducible.

Ownership: grip replaces ``OUT/NAME`` whole, so it only ever replaces a folder it wrote
itself: one whose ``manifest.json`` is grip's (parseable, with :data:`MARKER_KEYS`) and that
holds nothing but that manifest and the files it lists; or an empty folder. Anything else
(a user's notes, the raw data itself) is refused with one line naming ``--out``
(:func:`target`, before any work, and again in :func:`write_dataset`). Raw inputs that lie in
the output folder, or an output folder inside a raw folder, are refused too.

The temporary names carry the writer's PID (``.NAME.tmp-PID``, ``.NAME.old-PID``). A run that
was killed leaves them behind; the next run (:func:`clean_stale`) removes those whose process
is gone, and puts an earlier output back that a killed run had already moved aside, but never
touches the folders of a run that is still going, nor a folder of such a name that grip did
not write (a temp folder carries the :data:`WRITING` marker from its first moment).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from grip_lightning.prep.errors import PrepareError, need_file, os_reason
from grip_lightning.prep.scenes import SCHEMA_VERSION, split_counts
from grip_lightning.util.processes import pid_alive

#: Bump when the prepared output for the same inputs and options changes.
PREP_VERSION = "4"  # 4: positions in float64 (scenes.SCHEMA_VERSION 3)
MANIFEST = "manifest.json"
#: Keys every manifest grip writes has: a manifest.json without them is not grip's.
MARKER_KEYS = ("fingerprint", "prep_version", "files")
#: Written first into a temp folder (and removed just before it is renamed into place): what
#: tells :func:`clean_stale` that a ``.NAME.tmp-PID`` folder is grip's own.
WRITING = ".grip-writing"


def sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def describe_sources(paths: list[Path], root: Path) -> list[dict[str, Any]]:
    """Name (relative to ``root``), size and hash of each raw input.

    Each must be a regular file (a named pipe would block the hash forever), and no two may
    have the same bytes: one recording twice (a copy, a link) would be split into train and
    test at once, a test leak.
    """
    out = []
    seen: dict[str, Path] = {}
    for p in paths:
        need_file(p)
        try:
            info = {"name": p.relative_to(root).as_posix(), "bytes": p.stat().st_size,
                    "sha256": sha256(p)}
        except OSError as e:
            raise PrepareError(p, f"cannot read it ({os_reason(e)})") from None
        first = seen.setdefault(info["sha256"], p)
        if first is not p:
            raise PrepareError(
                p, f"has the same bytes as {first} (sha256 {info['sha256'][:12]}...): one "
                "recording twice would be counted twice and split into train and test at "
                "once, a test leak (expected each recording once; remove the copy or link)",
            )
        out.append(info)
    return out


def fingerprint(dataset: str, options: dict[str, Any], sources: list[dict[str, Any]]) -> str:
    blob = json.dumps(
        {"schema": SCHEMA_VERSION, "prep": PREP_VERSION, "dataset": dataset,
         "options": options, "sources": sources},
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def json_load(path: str | Path) -> dict[str, Any]:
    return json.loads(Path(path).read_text())


# ------------------------------------------------------------------ ownership
def grip_manifest(folder: Path) -> dict[str, Any] | None:
    """``folder``'s manifest when it is one grip wrote (parseable, :data:`MARKER_KEYS`, a
    ``files`` table), else None."""
    p = Path(folder) / MANIFEST
    try:
        if p.is_symlink() or not p.is_file():
            return None
        m = json_load(p)
    except (OSError, ValueError):
        return None
    if not isinstance(m, dict) or any(k not in m for k in MARKER_KEYS):
        return None
    if not isinstance(m["files"], dict):
        return None
    return m


def foreign_entries(folder: Path) -> list[str]:
    """The entries of ``folder`` grip did not write: all of them without grip's manifest,
    else those that are neither the manifest nor a file it lists (a folder never is)."""
    folder = Path(folder)
    entries = sorted(folder.iterdir(), key=lambda p: p.name)
    m = grip_manifest(folder)
    if m is None:
        return [p.name for p in entries]
    ours = {MANIFEST, *m["files"]}
    return [p.name for p in entries
            if p.name not in ours or (p.is_dir() and not p.is_symlink())]


def _shown(names: list[str]) -> str:
    return ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")


def check_replaceable(folder: Path, flag: str = "--out") -> None:
    """Raise ``PrepareError`` unless ``folder`` may be replaced whole by a new output: it
    does not exist, or is an empty folder, or is a folder grip wrote holding only its own
    files. ``flag``: what the user sets to choose another path."""
    folder = Path(folder)
    hint = f"choose another path with {flag}"
    if folder.is_symlink():
        raise PrepareError(folder, f"is a symbolic link; grip writes its output as a real "
                           f"folder and does not replace links ({hint})")
    if not folder.exists():
        return
    if not folder.is_dir():
        raise PrepareError(folder, f"is a file, not a folder grip wrote ({hint})")
    foreign = foreign_entries(folder)
    if not foreign:
        return
    if grip_manifest(folder) is None:
        raise PrepareError(
            folder, f"exists and is not a folder grip wrote (it holds {_shown(foreign)} and no "
            f"manifest.json of grip's); grip replaces its output folder whole, so it writes "
            f"only into a new, empty or grip-written one ({hint})")
    raise PrepareError(
        folder, f"holds {_shown(foreign)}, which grip did not write; grip replaces this "
        f"folder whole (expected only the files its manifest.json lists: move the others, "
        f"or {hint})")


def _variants(path: Path) -> set[Path]:
    """The path as written (absolute) and with its links resolved."""
    return {Path(os.path.abspath(path)), Path(os.path.realpath(path))}


def _within(inner: Path, outer: Path) -> bool:
    return any(i == o or o in i.parents for i in _variants(inner) for o in _variants(outer))


def check_overlap(folder: Path, files: Sequence[Path] = (), folders: Sequence[Path] = (),
                  flag: str = "--out") -> None:
    """Refuse inputs and an output that overlap: a raw file or folder that is ``folder`` or
    lies inside it (replacing the output would delete it), or ``folder`` inside a raw folder
    (the output would be written among the raw data)."""
    folder = Path(folder)
    hint = f"choose another path with {flag}"
    for p in [*files, *folders]:
        if _within(Path(p), folder):
            where = "is" if _variants(Path(p)) & _variants(folder) else "is inside"
            raise PrepareError(p, f"{where} the output folder {folder}, which grip replaces "
                               f"whole (expected raw inputs outside it; {hint})")
    for d in folders:
        if _within(folder, Path(d)):
            raise PrepareError(folder, f"the output folder is inside the raw folder {d} "
                               f"(expected the output outside the raw inputs; {hint})")


def _first_existing(path: Path) -> Path:
    path = Path(os.path.abspath(path))
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def check_root(out: Path, flag: str = "--out") -> None:
    """``out`` (the output root) is a folder or can become one: no file in the way."""
    above = _first_existing(Path(out))
    if above.exists() and not above.is_dir():
        which = f"{flag} {out}" if above == Path(os.path.abspath(out)) else f"{flag} {out}'s path"
        raise PrepareError(above, f"is a file, not a folder (expected {which} to be a folder "
                           f"or a path to create; choose another path with {flag})")


def target(out: str | Path, name: str, files: Sequence[Path] = (),
           folders: Sequence[Path] = (), flag: str = "--out") -> Path:
    """``OUT/NAME``, checked before any work: no overlap with the raw ``files`` / ``folders``,
    no file in the way; leftovers of killed runs cleaned. Whether an existing folder may be
    replaced is :func:`existing`'s check (an up-to-date one is not written at all)."""
    folder = Path(out) / name
    check_overlap(folder, files, folders, flag)
    check_root(Path(out), flag)
    if folder.exists() and not folder.is_dir():
        check_replaceable(folder, flag)  # a file at OUT/NAME: say so now
    try:
        clean_stale(folder)
    except OSError as e:
        raise PrepareError(folder, f"cannot read it ({os_reason(e)}; {flag} sets "
                           "another path)") from None
    return folder


def existing(folder: Path, fp: str, force: bool = False, flag: str = "--out"
             ) -> dict[str, Any] | None:
    """The manifest of ``folder`` when it is up to date for ``fp`` (and not ``force``):
    nothing to write. Else None, once :func:`check_replaceable` has passed, so a folder grip
    may not replace is refused before the work, not after it."""
    folder = Path(folder)
    if not force and up_to_date(folder, fp):
        return {**json_load(folder / MANIFEST), "skipped": True}
    try:
        check_replaceable(folder, flag)
    except OSError as e:
        raise PrepareError(folder, f"cannot read it ({os_reason(e)}; {flag} sets "
                           "another path)") from None
    return None


def _ours(p: Path) -> bool:
    """A temp folder grip left: its marker, or grip's complete output, or nothing at all."""
    try:
        return (p / WRITING).is_file() or not foreign_entries(p)
    except OSError:
        return False


def clean_stale(folder: Path) -> list[Path]:
    """Remove the temp folders of dead earlier writes of ``folder``; returns what was removed.

    A write killed between its two renames has moved the earlier output to ``.NAME.old-PID``
    and not yet put the new one in place: that folder is renamed back first, so no good output
    is lost. Folders of live PIDs (a concurrent run, or a reused PID) are left alone, and so
    is a folder of such a name that grip did not write (no marker, not grip's output).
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
        if not _ours(p):
            continue
        if kind == "old" and not folder.exists() and not folder.is_symlink():
            try:
                os.rename(p, folder)
                continue
            except OSError:
                pass
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    return removed


def up_to_date(folder: Path, fp: str) -> bool:
    """True when ``folder`` holds a complete output with this fingerprint: grip's manifest
    and every file it lists with the listed size and SHA-256 (a flipped byte is a rebuild)."""
    folder = Path(folder)
    manifest = grip_manifest(folder)
    if manifest is None or manifest.get("fingerprint") != fp or not manifest["files"]:
        return False
    try:
        for name, info in manifest["files"].items():
            p = folder / name
            if p.is_symlink() or not p.is_file() or p.stat().st_size != info["bytes"]:
                return False
            if sha256(p) != info["sha256"]:
                return False
    except (OSError, KeyError, TypeError):
        return False
    return True


def write_parquet(table: pa.Table, path: Path) -> None:
    # zstd + stable row groups: small and byte-reproducible
    pq.write_table(
        table, path, compression="zstd", compression_level=3, row_group_size=1 << 20,
        use_dictionary=["source"],  # dictionary-encoding float arrays costs time, saves little
    )


def _claim_temp(p: Path) -> None:
    """Clear the way for this process's own temp folder ``p``: a leftover of grip's (an
    earlier run with this PID) goes; anything else there is refused, never removed."""
    if not (p.exists() or p.is_symlink()):
        return
    if p.is_dir() and not p.is_symlink() and _ours(p):
        shutil.rmtree(p)
        return
    raise PrepareError(p, "exists and is not a temporary folder grip wrote; grip needs this "
                       "name while writing (move it, or choose another path with --out)")


def write_error(folder: Path, e: OSError, flag: str = "--out") -> PrepareError:
    """The one line for an output that could not be written (read-only, disk full, ...)."""
    return PrepareError(folder, f"cannot write the prepared data ({os_reason(e)}); nothing "
                        f"was changed (expected a writable folder with free space; choose "
                        f"another path with {flag})")


def write_dataset(
    folder: Path,
    splits: dict[str, pa.Table],
    manifest: dict[str, Any],
    fp: str,
    extra_files: dict[str, Callable[[Path], None]] | None = None,
    flag: str = "--out",
) -> dict[str, Any]:
    """Write ``{split}.parquet`` + manifest.json into ``folder`` atomically; return manifest.

    An existing ``folder`` is replaced only when grip wrote it (:func:`check_replaceable`).
    A failure to write (read-only, disk full) is a ``PrepareError``; the earlier output, if
    any, is then left as it was and no temp folder remains.
    """
    folder = Path(folder)
    check_root(folder.parent, flag)
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        check_replaceable(folder, flag)
        clean_stale(folder)
        tmp = folder.parent / f".{folder.name}.tmp-{os.getpid()}"
        old = folder.parent / f".{folder.name}.old-{os.getpid()}"
        _claim_temp(tmp)
        _claim_temp(old)
        tmp.mkdir()
    except OSError as e:
        raise write_error(folder, e, flag) from None
    try:
        (tmp / WRITING).write_text(f"{os.getpid()}\n")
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
        (tmp / WRITING).unlink()
        if folder.exists():
            os.rename(folder, old)
        os.rename(tmp, folder)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if old.exists() and not folder.exists():
            with contextlib.suppress(OSError):  # else clean_stale puts it back next run
                os.rename(old, folder)
        if isinstance(e, OSError):
            raise write_error(folder, e, flag) from None
        raise
    shutil.rmtree(old, ignore_errors=True)
    return full
