"""Which folders a run may write into, and what ``--run.overwrite`` may remove.

A run folder is grip's when it carries the marker file :data:`MARKER` (written by the first
``grip fit|validate|test`` that uses it), or, for folders made before the marker existed,
when every entry in it is a name grip writes there (:data:`RUN_ENTRIES`). Any other existing
folder (a ``trainer.default_root_dir`` that holds the user's files, a ``run.dir`` given as a
run folder) is refused before any work, and ``--run.overwrite true`` removes only the
entries grip writes, never the rest.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

from grip_lightning.util.atomic import atomic_write
from grip_lightning.util.errors import GripError

#: the marker file of a run folder grip made
MARKER = ".grip_run"
#: what grip (and Lightning's loggers under it) writes into a run folder
RUN_ENTRIES = frozenset({
    MARKER, "checkpoints", "metrics.csv", "hparams.yaml", "config.yaml",
    "config_validate.yaml", "config_test.yaml", "versions.json", "wandb", "wandb_id",
    "tensorboard", "figures", "ablation.json", "submission.txt", "lightning_logs",
})
#: a temp file of an interrupted atomic write (``util/atomic.py``) of one of those
_TEMP = re.compile(r"\.(?P<name>[^/]+?)\.[^.]+\.tmp")
#: a run name: one plain path component
_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9._-]*")


class RunFolderError(GripError):
    """A run name or run folder that grip may not use."""


def check_run_name(name: str) -> None:
    """One plain path component: letters, digits, ``. _ -``, not ``.`` or ``..`` (the run
    would land outside ``run.dir``) and not starting with a dot."""
    if not _NAME.fullmatch(name) or name in (".", ".."):
        raise RunFolderError(f"run.name {name!r}: expected one folder name of letters, "
                             "digits, . _ - (not starting with a dot)")


def _grip_entry(name: str) -> bool:
    m = _TEMP.fullmatch(name)
    return name in RUN_ENTRIES or bool(m and m.group("name") in RUN_ENTRIES)


def foreign_entries(folder: Path) -> list[str]:
    """The entries of ``folder`` that grip does not write into a run folder."""
    return sorted(p.name for p in folder.iterdir() if not _grip_entry(p.name))


def is_run_folder(folder: Path) -> bool:
    """Whether ``folder`` is a run folder grip made (its marker, or only grip's entries)."""
    if (folder / MARKER).is_file():
        return True
    return folder.is_dir() and not foreign_entries(folder)


def claim(folder: Path, flag: str) -> None:
    """Make ``folder`` a run folder before a run writes into it: create it (with the marker),
    or accept an existing one that is grip's; refuse anything else. ``flag`` names what the
    user sets to choose another folder."""
    if folder.exists() and not folder.is_dir():
        raise RunFolderError(f"{folder}: is a file, not a run folder; choose another {flag}")
    if folder.is_dir() and not is_run_folder(folder):
        others = foreign_entries(folder)
        shown = ", ".join(others[:3]) + (" ..." if len(others) > 3 else "")
        raise RunFolderError(
            f"{folder}: exists and is not a grip run folder (it holds {shown}, which grip "
            f"did not write); choose another {flag}")
    folder.mkdir(parents=True, exist_ok=True)
    if not (folder / MARKER).is_file():
        text = json.dumps({"grip_run": 1}) + "\n"
        atomic_write(folder / MARKER, lambda tmp: tmp.write_text(text))


def clear(folder: Path) -> None:
    """``--run.overwrite``: remove what grip wrote in the run folder (its checkpoints, logs,
    configs, figures), keep the marker and anything else (a user's notes)."""
    if not is_run_folder(folder):
        raise RunFolderError(f"{folder}: not a grip run folder; nothing removed")
    for p in folder.iterdir():
        if p.name == MARKER or not _grip_entry(p.name):
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
