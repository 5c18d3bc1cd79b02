"""Atomic output folders: what a killed ``grip prepare`` leaves behind is cleaned up later.

A run writes ``OUT/.NAME.tmp-PID`` and (while swapping) ``OUT/.NAME.old-PID``; a kill leaves
them. The next run removes those of dead PIDs, restores an earlier output a killed swap had
moved aside, and never touches the folders of a run that is still alive.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from grip_lightning.prep import output, table

CSV = "frame,agent,x,y\n" + "".join(f"{f},{a},{f + a}.0,{a}.0\n" for f in range(6)
                                    for a in (1, 2))
OPTS = table.Options(name="walk", frame="frame", agent="agent", x="x", y="y", units="m",
                     dt=0.1, history=2, future=2, val_frac=0.0, test_frac=0.0)


def dead_pid() -> int:
    """The PID of a process that has exited (and been reaped)."""
    p = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                       capture_output=True, text=True, check=True)
    return int(p.stdout)


@pytest.fixture()
def raw(tmp_path) -> Path:
    p = tmp_path / "walk.csv"
    p.write_text(CSV)
    return p


def make_dir(path: Path) -> Path:
    """What a grip write killed mid-way leaves: its marker, a half-written file."""
    path.mkdir()
    (path / output.WRITING).write_text("1\n")
    (path / "train.parquet").write_bytes(b"half written")
    return path


def test_killed_run_leftovers_are_removed_by_the_next_run(raw, tmp_path):
    out = tmp_path / "out"
    table.prepare([raw], out, OPTS, progress=False)
    pid, pid2 = dead_pid(), dead_pid()
    make_dir(out / f".walk.tmp-{pid}")
    shutil.copytree(out / "walk", out / f".walk.old-{pid2}")  # swapped, clean-up not done
    make_dir(out / f".other.tmp-{pid}")  # another dataset's: left to its own next run
    table.prepare([raw], out, OPTS, progress=False, force=True)
    assert sorted(os.listdir(out)) == [f".other.tmp-{pid}", "walk"]
    assert output.up_to_date(out / "walk", table.prepare([raw], out, OPTS,
                                                         progress=False)["fingerprint"])


def test_leftovers_go_even_when_the_output_is_up_to_date(raw, tmp_path):
    out = tmp_path / "out"
    table.prepare([raw], out, OPTS, progress=False)
    make_dir(out / f".walk.tmp-{dead_pid()}")
    assert table.prepare([raw], out, OPTS, progress=False)["skipped"] is True
    assert os.listdir(out) == ["walk"]


def test_a_live_run_keeps_its_temp_folder(raw, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        busy = make_dir(out / f".walk.tmp-{live.pid}")
        table.prepare([raw], out, OPTS, progress=False)
        assert busy.is_dir() and (busy / "train.parquet").read_bytes() == b"half written"
        assert sorted(os.listdir(out)) == [busy.name, "walk"]
    finally:
        live.kill()
        live.wait()


def test_folders_of_grips_temp_names_that_grip_did_not_write_are_kept(raw, tmp_path):
    """A user's folder named like a temp folder of a dead PID (no marker, not grip's output)
    is neither removed nor renamed into place."""
    out = tmp_path / "out"
    out.mkdir()
    pid = dead_pid()
    for kind in ("tmp", "old"):
        mine = out / f".walk.{kind}-{pid}"
        mine.mkdir()
        (mine / "notes.txt").write_text("mine\n")
    table.prepare([raw], out, OPTS, progress=False)
    for kind in ("tmp", "old"):
        assert (out / f".walk.{kind}-{pid}" / "notes.txt").read_text() == "mine\n"
    assert (out / "walk" / output.MANIFEST).is_file()


def test_a_swap_killed_between_renames_gets_the_earlier_output_back(raw, tmp_path):
    out = tmp_path / "out"
    table.prepare([raw], out, OPTS, progress=False)
    pid = dead_pid()
    before = {p.name: p.read_bytes() for p in (out / "walk").iterdir()}
    os.rename(out / "walk", out / f".walk.old-{pid}")  # killed after the first rename
    make_dir(out / f".walk.tmp-{pid}")
    m = table.prepare([raw], out, OPTS, progress=False)
    assert m["skipped"] is True, "the earlier good output was lost"
    assert {p.name: p.read_bytes() for p in (out / "walk").iterdir()} == before
    assert os.listdir(out) == ["walk"]


def test_a_real_kill_while_writing_then_a_rerun(raw, tmp_path):
    out = tmp_path / "out"
    code = (  # dies like a SIGKILL (no clean-up) in the middle of writing train.parquet
        "import os\n"
        "from grip_lightning.prep import output, table\n"
        "def killed(table_, path):\n"
        "    path.write_bytes(b'part')\n"
        "    os._exit(9)\n"
        "output.write_parquet = killed\n"
        f"opts = table.Options(**{OPTS.__dict__!r})\n"
        f"table.prepare([{str(raw)!r}], {str(out)!r}, opts, progress=False)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 9, r.stderr
    left = os.listdir(out)
    assert len(left) == 1 and left[0].startswith(".walk.tmp-"), left
    table.prepare([raw], out, OPTS, progress=False)
    assert os.listdir(out) == ["walk"]
