"""One error type for bad input, so every reader reports ``file:line: what was expected``."""

from __future__ import annotations

from pathlib import Path


class PrepareError(Exception):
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
