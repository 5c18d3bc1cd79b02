"""The reliability suite's tools: each case is a row (the command, the exit status and the
message it must print) run against a folder whose every file is hashed before and after, so
a case that deletes, truncates or rewrites anything it was not asked to write fails.
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass, field
from pathlib import Path


def snapshot(*roots: Path) -> dict[str, str]:
    """``path -> sha256`` of every regular file under ``roots`` (links by their target's
    text, other special files by their kind): what "byte-identical" is checked against."""
    out: dict[str, str] = {}
    for root in roots:
        root = Path(root)
        if root.is_file() or root.is_symlink():
            items = [root]
        elif root.is_dir():
            items = sorted(p for p in root.rglob("*"))
        else:
            continue
        for p in items:
            if p.is_symlink():
                out[str(p)] = "link:" + os.readlink(p)
            elif p.is_file():
                out[str(p)] = hashlib.sha256(p.read_bytes()).hexdigest()
            elif p.is_dir():
                out[str(p)] = "dir"
            else:
                out[str(p)] = "special"
    return out


def assert_unchanged(before: dict[str, str], after: dict[str, str]) -> None:
    """Every path of ``before`` is still there with the same bytes (new paths are allowed:
    a refused command may leave nothing, but this checks what it must not touch)."""
    lost = sorted(set(before) - set(after))
    changed = sorted(p for p in before if p in after and after[p] != before[p])
    assert not lost, f"deleted: {lost[:5]}"
    assert not changed, f"changed: {changed[:5]}"


@dataclass(frozen=True)
class Case:
    """One row: ``argv`` (``{tmp}`` and other ``{names}`` are filled in by the test), the
    exit status, and a regular expression the one ``grip: error:`` line must match."""

    id: str
    argv: tuple[str, ...]
    rc: int = 2
    message: str = ""
    keep: tuple[str, ...] = field(default_factory=tuple)  # paths (templated) to snapshot


def check_error(rc: int, err: str, case: Case) -> None:
    """The status, a single ``grip: error:`` line matching the case, no traceback."""
    assert "Traceback" not in err, err
    assert rc == case.rc, f"{case.id}: exit {rc}, expected {case.rc}; stderr: {err[-800:]}"
    if case.rc == 2:
        lines = [ln for ln in err.splitlines() if ln.startswith("grip: error:")]
        assert len(lines) == 1, f"{case.id}: expected one grip: error: line, got {err!r}"
        assert not lines[0].startswith("grip: error: grip:"), lines[0]
        assert re.search(case.message, lines[0]), f"{case.id}: {lines[0]!r} !~ {case.message!r}"
