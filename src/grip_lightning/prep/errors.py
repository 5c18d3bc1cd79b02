"""One error type for bad input, so every reader reports ``file:line: what was expected``."""

from __future__ import annotations

from pathlib import Path

from grip_lightning.util.errors import GripError


class PrepareError(GripError):
    """Bad raw input or a missing folder. ``str()`` is the one-line message the CLI prints."""

    def __init__(self, path: str | Path | None, message: str, line: int | None = None) -> None:
        self.path = None if path is None else str(path)
        self.line = line
        # one line whatever the message quotes (a header or value from a garbage file)
        self.message = message.replace("\r", "\\r").replace("\n", "\\n")
        where = self.path or ""
        if line is not None:
            where = f"{where}:{line}"
        super().__init__(f"{where}: {self.message}" if where else self.message)


def need_file(path: str | Path, expected: str | None = None) -> None:
    """Raise ``PrepareError`` unless ``path`` is a file: a folder given where a file is
    wanted is named as such, not as a file that is missing."""
    path = Path(path)
    if path.is_file():
        return
    what = f" (expected {expected})" if expected else ""
    if path.is_dir():
        raise PrepareError(path, f"is a folder, not a file{what}")
    raise PrepareError(path, f"file not found{what}")
