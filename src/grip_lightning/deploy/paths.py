"""Output paths checked before the work: an export or a prediction takes minutes, and a
``--out`` that cannot be written should fail in the first second, as one line, with nothing
written (the writes themselves are atomic: ``util/atomic.py``).
"""

from __future__ import annotations

import os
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
