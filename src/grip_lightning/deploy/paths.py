"""Output paths checked before the work: an export or a prediction takes minutes, and a
``--out`` that cannot be written should fail in the first second, as one line, with nothing
written (the writes themselves are atomic: ``util/atomic.py``).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

from grip_lightning.util.errors import GripError


class OutPathError(GripError):
    """An output path that cannot be written (the CLI prints it as ``grip: error: ...``)."""


def _first_existing(path: Path) -> Path:
    """``path`` or the nearest folder above it that exists (what ``mkdir -p`` starts from)."""
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def check_out_file(path: str | Path, error: type[Exception] = OutPathError) -> None:
    """Raise ``error`` if ``path`` cannot become an output file: a folder at the path, a file
    where a folder above it should be, or a folder this user may not write in."""
    path = Path(path)
    if path.is_dir():
        raise error(f"{path}: is a folder (expected an output file path)")
    _check_creatable(path.parent, path.name, error)


def check_out_dir(path: str | Path, error: type[Exception] = OutPathError) -> None:
    """Raise ``error`` if ``path`` cannot be (or become) an output folder."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise error(f"{path}: is a file (expected an output folder)")
    _check_creatable(path, None, error)


def _check_creatable(folder: Path, name: str | None, error: type[Exception]) -> None:
    above = _first_existing(folder)
    what = f"to hold {name}" if name else f"for {folder}"
    if above.exists() and not above.is_dir():
        raise error(f"{above}: is a file (expected a folder, {what})")
    if above.is_dir() and not os.access(above, os.W_OK | os.X_OK):
        raise error(f"{above}: permission denied (cannot write {name or folder} there)")


#: The file that makes a folder a prepared dataset, and the keys that make it grip's (those
#: of ``prep/output.py``'s MANIFEST and MARKER_KEYS; not imported: that module loads pyarrow).
_MANIFEST = "manifest.json"
_MARKER_KEYS = ("fingerprint", "prep_version", "files")


def prepared_folder_of(path: str | Path) -> Path | None:
    """The prepared dataset folder ``path`` lies in (itself or a folder above it whose
    manifest.json is grip's: a JSON object with the marker keys), or None. Its files
    belong to ``grip prepare`` (the manifest lists their sizes and hashes)."""
    import json

    here = Path(os.path.abspath(path))
    for folder in (here, *here.parents):
        manifest = folder / _MANIFEST
        try:
            data = json.loads(manifest.read_bytes()) if manifest.is_file() else None
        except (OSError, ValueError, RecursionError):
            data = None  # unreadable or not JSON: not grip's
        if isinstance(data, dict) and all(k in data for k in _MARKER_KEYS):
            return folder
    return None


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def check_out_apart(path: str | Path, inputs: Iterable[str | Path | None] = (),
                    error: type[Exception] = OutPathError) -> None:
    """Raise ``error`` if the output file ``path`` would overwrite what a command reads: a
    file inside a prepared dataset folder (:func:`prepared_folder_of`: ``--out D/test.parquet``
    would replace the split it was predicted from, and ``grip prepare`` would no longer see
    its folder as intact), or the same file as one of ``inputs`` (the same path, a link to
    it, or ``..`` spelled in it). ``None`` inputs are skipped; so are inputs not there."""
    path = Path(path)
    inside = prepared_folder_of(path.parent) if path.name else None
    if inside is not None:
        raise error(f"{path}: is inside the prepared dataset folder {inside} (its files "
                    "belong to grip prepare; write outputs elsewhere)")
    resolved = Path(os.path.realpath(path))
    for given in inputs:
        if given is None:
            continue
        src = Path(given)
        if resolved == Path(os.path.realpath(src)) or _same_file(path, src):
            raise error(f"{path}: is an input of this command ({src}); writing there would "
                        "destroy it (expected another output path)")
