"""The errors of the deploy code: a model file that does not load, a model that does not fit
the data, and (``HistoryError``, raised by ``data.online``) an on-line history the model
cannot read.
"""

from __future__ import annotations

from grip_lightning.data.errors import HistoryError
from grip_lightning.util.errors import GripError

__all__ = ["HistoryError", "ModelError", "first_line"]


class ModelError(GripError, ValueError):
    """A checkpoint or exported file that cannot be loaded, or a model that does not fit the
    data it is given (history or horizon of other lengths).

    A ``GripError``, so every ``grip`` verb that takes ``--ckpt`` prints it as one
    ``grip: error: FILE: ...`` line with exit status 2, without per-verb handling; a
    ``ValueError``, as the Predictor's checks raised before this class existed.
    """


def first_line(e: BaseException, limit: int = 240) -> str:
    """``Type: first line of the message``, short: library errors run over many lines."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    text = lines[0] if lines else ""
    if len(text) > limit // 2 and ". " in text:  # torch's long messages: the first sentence
        text = text.split(". ")[0] + "."
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return f"{type(e).__name__}: {text}" if text else type(e).__name__
