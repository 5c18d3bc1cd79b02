"""One error type for bad input, so every reader reports ``file:line: what was expected``."""

from __future__ import annotations

import stat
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
    """Raise ``PrepareError`` unless ``path`` is a regular file (or a link to one): a folder
    given where a file is wanted is named as such, not as a file that is missing, and a named
    pipe, socket or device is refused before anything opens it (reading a FIFO blocks)."""
    path = Path(path)
    what = f" (expected {expected})" if expected else ""
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        broken = " (a broken symbolic link)" if path.is_symlink() else ""
        raise PrepareError(path, f"file not found{broken}{what}") from None
    except OSError as e:
        raise PrepareError(path, f"cannot read it ({os_reason(e)}){what}") from None
    if stat.S_ISREG(mode):
        return
    if stat.S_ISDIR(mode):
        raise PrepareError(path, f"is a folder, not a file{what}")
    raise PrepareError(path, f"is {special_kind(mode)}, not a regular file{what}")


def special_kind(mode: int) -> str:
    """What a non-regular, non-folder file is, in words (for messages)."""
    if stat.S_ISFIFO(mode):
        return "a named pipe (FIFO)"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return "a special file"


def os_reason(e: OSError) -> str:
    """An ``OSError``'s reason in one line, without the path (the message names it)."""
    text = e.strerror or str(e) or type(e).__name__
    return text.strip().splitlines()[0] if text.strip() else type(e).__name__
