"""Checkpoints written whole or not at all.

Lightning's ``TorchCheckpointIO`` writes through an fsspec transaction whose temp file sits
in the system temp folder; the commit then *copies* it over the target when that is another
file system, so a disk that fills during the copy leaves a truncated ``last.ckpt`` where the
good one was. Here the file is written beside the target, flushed to disk and renamed over
it (atomic on one file system): a failure leaves the previous checkpoint as it was.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import torch
from lightning.fabric.plugins import TorchCheckpointIO


class AtomicCheckpointIO(TorchCheckpointIO):
    """``TorchCheckpointIO`` with a temp file beside the target and an ``os.replace``."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any,
                        storage_options: Any | None = None) -> None:
        if storage_options is not None:
            raise TypeError("AtomicCheckpointIO takes no storage_options")
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        torch.save(checkpoint, buf)  # serialised first: nothing touches the disk on failure
        tmp = path.parent / f".{path.name}.{os.getpid()}.tmp"
        try:
            with open(tmp, "wb") as f:
                f.write(buf.getbuffer())
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
