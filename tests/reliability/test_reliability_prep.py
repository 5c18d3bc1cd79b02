"""``grip prepare`` on bad or hostile input: one ``grip: error:`` line, exit status 2, and
every file that was there before (the raw inputs, the user's own files, an earlier good
output) byte-identical after; nothing half-written left behind.

Each row is a command run in-process (``grip_in_process``) against a fresh copy of a small
synthetic world: ApolloScape-like raw text (4 recordings of 14 frames, 2 agents), a raw
NGSIM file (18 columns, feet), a CSV table, and earlier good outputs of apolloscape and the
table (``out/apolloscape``, ``out/walk``). A row's ``setup`` makes its one defect in the copy.
"""

from __future__ import annotations

import errno
import os
import re
import shutil
import signal
from collections.abc import Callable
from pathlib import Path

import pytest
from conftest import grip_in_process
from reliability_harness import Case, assert_unchanged, check_error, snapshot

RECORDINGS = 4
FRAMES = 14


# ------------------------------------------------------------------ the synthetic world
def apollo_lines(rec: int, step: int = 1) -> list[str]:
    """One recording: frames 0..FRAMES-1 (ids ``step`` apart), agents 1 (car) and 2
    (pedestrian) in every frame. Line 2f + a is frame f, agent a (1-based lines)."""
    out = []
    for f in range(FRAMES):
        for oid, typ in ((1, 1), (2, 3)):
            x, y = 10.0 * rec + 1.5 * f + oid, 5.0 * oid + 0.1 * f
            out.append(f"{f * step} {oid} {typ} {x:.3f} {y:.3f} 0.000 4.0 1.8 1.5 0.100")
    return out


def submit_lines() -> list[str]:
    """Two sequences of 6 consecutive frames (0..5, 100..105), one agent each."""
    return [f"{s + f} 1 1 {1.0 + f:.3f} 2.000 0.000 4.0 1.8 1.5 0.000"
            for s in (0, 100) for f in range(6)]


def ngsim_lines() -> list[str]:
    """Raw NGSIM text: 2 vehicles, 10 Hz frames 1..100, feet."""
    rows = []
    for v in (1, 2):
        for f in range(1, 101):
            rows.append(" ".join([
                str(v), str(f), "100", str(1113433135300 + 100 * f), f"{12.0 * v:.3f}",
                f"{1000.0 * v + 5.0 * f:.3f}", "6451203.729", "1873252.549", "15.0", "6.40",
                "2", "50.00", "0.00", str(v), "0", "0", "0.00", "0.00",
            ]))
    return rows


#: frame,agent,x,y; line 2 + 2f + (a - 1) is frame f, agent a (the header is line 1)
CSV = "frame,agent,x,y\n" + "".join(f"{f},{a},{f + a}.0,{a}.0\n" for f in range(6)
                                    for a in (1, 2))

APOLLO = ("prepare", "apolloscape", "--quiet")
NGSIM = ("prepare", "ngsim", "--quiet")
TABLE = ("prepare", "table", "--quiet", "--name", "walk", "--frame", "frame", "--agent",
         "agent", "--x", "x", "--y", "y", "--units", "m", "--dt", "0.1", "--history", "2",
         "--future", "2", "--val_frac", "0", "--test_frac", "0")


def write_lines(path: Path, lines: list[str]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(line + "\n" for line in lines))
    return path


def rec(w: Path, i: int) -> Path:
    return w / "raw" / "prediction_train" / f"result_{i}_frame.txt"


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    """The world every case copies: raw inputs and the earlier good outputs."""
    from grip_lightning.prep import apolloscape, table

    w = tmp_path_factory.mktemp("world") / "w"
    for i in range(RECORDINGS):
        write_lines(rec(w, i), apollo_lines(i))
    write_lines(w / "raw" / "prediction_test" / "prediction_test.txt", submit_lines())
    write_lines(w / "road.txt", ngsim_lines())
    (w / "walk.csv").write_text(CSV)
    apolloscape.prepare(w / "raw", w / "out", progress=False)
    table.prepare([w / "walk.csv"], w / "out", table.Options(
        name="walk", frame="frame", agent="agent", x="x", y="y", units="m", dt=0.1,
        history=2, future=2, val_frac=0.0, test_frac=0.0), progress=False)
    return w


# ------------------------------------------------------------------ defects (setups)
def edit_line(path: Path, line: int, field: int, value: str, sep: str = " ") -> None:
    """Field ``field`` (0-based) of 1-based ``line`` of ``path`` set to ``value``."""
    lines = path.read_text().splitlines()
    parts = lines[line - 1].split(sep)
    parts[field] = value
    lines[line - 1] = sep.join(parts)
    path.write_text("\n".join(lines) + "\n")


def move(src: Path, dest: Path) -> None:
    dest.parent.mkdir(parents=True, exist_ok=True)
    os.rename(src, dest)


def user_folder(folder: Path) -> None:
    folder.mkdir(parents=True)
    (folder / "notes.txt").write_text("my notes, not grip's\n")


def disk_full(monkeypatch: pytest.MonkeyPatch, code: int = errno.ENOSPC) -> None:
    """The first Parquet file of the write gets half-way, then the OS refuses."""
    from grip_lightning.prep import output

    def write(table, path):  # noqa: ANN001, ANN202 - output.write_parquet's signature
        Path(path).write_bytes(b"PAR1 part")
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(output, "write_parquet", write)


def flip_bytes(path: Path) -> None:
    data = bytearray(path.read_bytes())
    for i in (len(data) // 3, len(data) // 2, len(data) // 2 + 1):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


Setup = Callable[[Path, pytest.MonkeyPatch], None]
NOTHING: Setup = lambda w, mp: None  # noqa: E731

#: (case, setup) rows; ``{w}`` is the case's copy of the world
CASES: list[tuple[Case, Setup]] = [
    # 1. ownership and overlap
    (Case("apollo: the output folder is the raw folder",
          (*APOLLO, "--raw", "{w}/x/apolloscape", "--out", "{w}/x"), 2,
          r"x/apolloscape: is the output folder .*--out"),
     lambda w, mp: move(w / "raw", w / "x" / "apolloscape")),
    (Case("apollo: the raw folder is inside grip's output folder",
          (*APOLLO, "--raw", "{w}/out/apolloscape/raw", "--out", "{w}/out"), 2,
          r"apolloscape/raw: is inside the output folder .*--out"),
     lambda w, mp: shutil.copytree(w / "raw", w / "out" / "apolloscape" / "raw")),
    (Case("apollo: the output folder is inside the raw folder",
          (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/raw/processed"), 2,
          r"inside the raw folder .*--out"), NOTHING),
    (Case("apollo: OUT/apolloscape is the user's folder",
          (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/mine"), 2,
          r"mine/apolloscape: exists and is not a folder grip wrote \(it holds notes\.txt.*"
          r"--out"),
     lambda w, mp: user_folder(w / "mine" / "apolloscape")),
    (Case("apollo: the user's file inside grip's output (a rebuild is due)",
          (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/out", "--stride", "2"), 2,
          r"out/apolloscape: holds notes\.txt, which grip did not write.*--out"),
     lambda w, mp: (w / "out" / "apolloscape" / "notes.txt").write_text("mine\n")),
    (Case("apollo: --out is a file",
          (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/afile"), 2,
          r"afile: is a file, not a folder .*--out"),
     lambda w, mp: (w / "afile").write_text("a file\n")),
    (Case("apollo: OUT/apolloscape is a file",
          (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/f"), 2,
          r"f/apolloscape: is a file, not a folder grip wrote .*--out"),
     lambda w, mp: write_lines(w / "f" / "apolloscape", ["a file"])),
    (Case("apollo: OUT/apolloscape is a link to grip's output (a rebuild is due)",
          (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/linked", "--stride", "2"), 2,
          r"linked/apolloscape: is a symbolic link; .*--out"),
     lambda w, mp: (w / "linked").mkdir() or (w / "linked" / "apolloscape").symlink_to(
         w / "out" / "apolloscape")),
    (Case("ngsim: the raw file is inside OUT/ngsim",
          (*NGSIM, "--raw", "{w}/x/ngsim/road.txt", "--out", "{w}/x"), 2,
          r"x/ngsim/road\.txt: is inside the output folder .*--out"),
     lambda w, mp: move(w / "road.txt", w / "x" / "ngsim" / "road.txt")),
    (Case("ngsim: --out is a file",
          (*NGSIM, "--raw", "{w}/road.txt", "--out", "{w}/road.txt"), 2,
          r"road\.txt: is a file, not a folder .*--out"), NOTHING),
    (Case("table: OUT/NAME holds the user's notes",
          (*TABLE, "--raw", "{w}/walk.csv", "--out", "{w}/mine"), 2,
          r"mine/walk: exists and is not a folder grip wrote.*--out"),
     lambda w, mp: user_folder(w / "mine" / "walk")),
    (Case("table: a raw file inside grip's output folder",
          (*TABLE, "--raw", "{w}/out/walk/walk.csv", "--out", "{w}/out"), 2,
          r"out/walk/walk\.csv: is inside the output folder"),
     lambda w, mp: shutil.copyfile(w / "walk.csv", w / "out" / "walk" / "walk.csv")),
    # 2. one recording twice
    (Case("apollo: a recording linked under another name",
          (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/out"), 2,
          r"result_9_frame\.txt: has the same bytes as \S*result_0_frame\.txt .*test leak"),
     lambda w, mp: rec(w, 9).symlink_to(rec(w, 0))),
    (Case("apollo: a recording copied under another name",
          (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/out"), 2,
          r"result_9_frame\.txt: has the same bytes as \S*result_2_frame\.txt"),
     lambda w, mp: shutil.copyfile(rec(w, 2), rec(w, 9))),
    (Case("ngsim: one file given twice under two names",
          (*NGSIM, "--raw", "{w}/road.txt", "{w}/road2.txt", "--out", "{w}/out"), 2,
          r"road2\.txt: has the same bytes as \S*road\.txt"),
     lambda w, mp: shutil.copyfile(w / "road.txt", w / "road2.txt")),
    (Case("table: one file and a link to it",
          (*TABLE, "--raw", "{w}/walk.csv", "{w}/link.csv", "--out", "{w}/out",
           "--split", "leave-one-out", "--test_source", "link"), 2,
          r"link\.csv: has the same bytes as \S*walk\.csv"),
     lambda w, mp: (w / "link.csv").symlink_to(w / "walk.csv")),
    # 3. another frame rate
    (Case("apollo: a recording whose frame ids step by 2",
          (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/out"), 2,
          r"result_1_frame\.txt:3: frame_id 2 follows 0: .*step by 2 \(expected steps of 1"),
     lambda w, mp: write_lines(rec(w, 1), apollo_lines(1, step=2))),
    # 4. values that are not finite, or not once stored as float32
    (Case("apollo: x = 1e39 (float32 overflow)",
          (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/out"), 2,
          r"result_2_frame\.txt:3: column x is out of range: '1e39' \(expected a finite"),
     lambda w, mp: edit_line(rec(w, 2), 3, 3, "1e39")),
    (Case("apollo: y = -3.5e38",
          (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/out"), 2,
          r"result_0_frame\.txt:5: column y is out of range: '-3\.5e38'"),
     lambda w, mp: edit_line(rec(w, 0), 5, 4, "-3.5e38")),
    (Case("apollo: heading nan",
          (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/out"), 2,
          r"result_3_frame\.txt:4: column heading is NaN or infinite: 'nan'"),
     lambda w, mp: edit_line(rec(w, 3), 4, 9, "nan")),
    (Case("apollo: x inf in the test input",
          (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/out"), 2,
          r"prediction_test\.txt:2: column x is NaN or infinite: 'inf'"),
     lambda w, mp: edit_line(w / "raw" / "prediction_test" / "prediction_test.txt", 2, 3,
                             "inf")),
    (Case("ngsim: Local_X = 1e39",
          (*NGSIM, "--raw", "{w}/road.txt", "--out", "{w}/out"), 2,
          r"road\.txt:7: column Local_X is out of range: '1e39'"),
     lambda w, mp: edit_line(w / "road.txt", 7, 4, "1e39")),
    (Case("table: x = 1e39",
          (*TABLE, "--raw", "{w}/walk.csv", "--out", "{w}/out"), 2,
          r"walk\.csv:4: column x is out of range: '1e39'"),
     lambda w, mp: edit_line(w / "walk.csv", 4, 2, "1e39", sep=",")),
    (Case("table: x = -Infinity",
          (*TABLE, "--raw", "{w}/walk.csv", "--out", "{w}/out"), 2,
          r"walk\.csv:5: column x is NaN or infinite: '-Infinity'"),
     lambda w, mp: edit_line(w / "walk.csv", 5, 2, "-Infinity", sep=",")),
    # 6. raw entries that are not regular files
    (Case("apollo: a named pipe among the recordings",
          (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/out"), 2,
          r"result_pipe_frame\.txt: is a named pipe \(FIFO\), not a regular file"),
     lambda w, mp: os.mkfifo(w / "raw" / "prediction_train" / "result_pipe_frame.txt")),
    (Case("apollo: the test input is a named pipe",
          (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/out"), 2,
          r"prediction_test\.txt: is a named pipe"),
     lambda w, mp: (os.unlink(w / "raw" / "prediction_test" / "prediction_test.txt"),
                    os.mkfifo(w / "raw" / "prediction_test" / "prediction_test.txt"))),
    (Case("apollo: a folder named *.txt among the recordings",
          (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/out"), 2,
          r"notes\.txt: is a folder, not a file"),
     lambda w, mp: (w / "raw" / "prediction_train" / "notes.txt").mkdir()),
    (Case("ngsim: a named pipe as --raw",
          (*NGSIM, "--raw", "{w}/pipe.txt", "--out", "{w}/out"), 2,
          r"pipe\.txt: is a named pipe"),
     lambda w, mp: os.mkfifo(w / "pipe.txt")),
    # 7. the write fails: one line, the earlier good output kept, no temp folder left
    (Case("apollo: the disk fills up mid-write",
          (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/out", "--stride", "2"), 2,
          r"out/apolloscape: cannot write the prepared data \(No space left on device\).*"
          r"--out"),
     lambda w, mp: disk_full(mp)),
    (Case("apollo: a read-only --out",
          (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/out", "--stride", "2"), 2,
          r"cannot write the prepared data \(Read-only file system\)"),
     lambda w, mp: disk_full(mp, errno.EROFS)),
    (Case("table: the disk fills up mid-write",
          (*TABLE, "--raw", "{w}/walk.csv", "--out", "{w}/out", "--stride", "2"), 2,
          r"out/walk: cannot write the prepared data \(No space left on device\)"),
     lambda w, mp: disk_full(mp)),
]

TEMP = re.compile(r"\..+\.(tmp|old|download)-\d+.*")


def _alarm(signum, frame):  # noqa: ANN001, ANN202 - a signal handler
    raise TimeoutError("grip prepare hung (a blocking read?)")


def run_case(case: Case, w: Path, capsys) -> tuple[int, str, str]:
    """The case's command on ``w``, cut off after 20 s (a FIFO read would block forever)."""
    argv = [a.format(w=w) for a in case.argv]
    before = signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(20)
    try:
        return grip_in_process(argv, capsys)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, before)


@pytest.mark.parametrize("case,setup", CASES, ids=[c.id for c, _ in CASES])
def test_prepare_refuses_and_keeps_every_file(case, setup, world, tmp_path, capsys,
                                              monkeypatch):
    w = tmp_path / "w"
    shutil.copytree(world, w, symlinks=True)
    setup(w, monkeypatch)
    before = snapshot(w)
    rc, _, err = run_case(case, w, capsys)
    check_error(rc, err, case)
    assert_unchanged(before, snapshot(w))
    left = [str(p) for p in w.rglob(".*") if TEMP.fullmatch(p.name)]
    assert not left, f"temp folders left behind: {left}"


# ------------------------------------------------------------------ 5. content, not sizes
def test_flipped_bytes_in_an_output_are_rebuilt_not_up_to_date(world, tmp_path, capsys):
    w = tmp_path / "w"
    shutil.copytree(world, w, symlinks=True)
    val = w / "out" / "apolloscape" / "val.parquet"
    good = val.read_bytes()
    flip_bytes(val)
    assert len(val.read_bytes()) == len(good)
    raw = snapshot(w / "raw")
    rc, out, err = run_case(Case("rebuild", (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/out"),
                                 0), w, capsys)
    assert rc == 0, err
    assert "up to date" not in out and "written" in out, out
    assert val.read_bytes() == good  # the same inputs and options give the same bytes
    assert_unchanged(raw, snapshot(w / "raw"))
    rc, out, _ = run_case(Case("again", (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/out"), 0),
                          w, capsys)
    assert rc == 0 and "up to date" in out, out


def test_an_up_to_date_output_with_the_users_file_is_left_alone(world, tmp_path, capsys):
    """Nothing to write: the user's file in grip's folder is no reason to refuse."""
    w = tmp_path / "w"
    shutil.copytree(world, w, symlinks=True)
    (w / "out" / "apolloscape" / "notes.txt").write_text("mine\n")
    before = snapshot(w)
    rc, out, err = run_case(Case("ok", (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/out"), 0),
                            w, capsys)
    assert rc == 0 and "up to date" in out, err
    assert_unchanged(before, snapshot(w))


def test_an_empty_output_folder_is_used(world, tmp_path, capsys):
    w = tmp_path / "w"
    shutil.copytree(world, w, symlinks=True)
    (w / "empty" / "walk").mkdir(parents=True)
    rc, out, err = run_case(Case("ok", (*TABLE, "--raw", "{w}/walk.csv", "--out", "{w}/empty"),
                                 0), w, capsys)
    assert rc == 0, err
    assert (w / "empty" / "walk" / "manifest.json").is_file()


def test_a_missed_frame_is_no_other_frame_rate(world, tmp_path, capsys):
    """A gap (frame 7 missing: one step of 2 among steps of 1) is a missed detection, as
    the Predictor reads it, not another frame rate: prepared, the agents invalid there."""
    w = tmp_path / "w"
    shutil.copytree(world, w, symlinks=True)
    write_lines(rec(w, 1), [ln for ln in apollo_lines(1) if not ln.startswith("7 ")])
    rc, out, err = run_case(Case("ok", (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/out"), 0),
                            w, capsys)
    assert rc == 0 and "written" in out, err


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only folder anyway")
def test_a_really_read_only_out(world, tmp_path, capsys):
    w = tmp_path / "w"
    shutil.copytree(world, w, symlinks=True)
    before = snapshot(w)
    case = Case("ro", (*APOLLO, "--raw", "{w}/raw", "--out", "{w}/out", "--stride", "2"), 2,
                r"out/apolloscape: cannot write the prepared data \(Permission denied\)")
    (w / "out").chmod(0o555)
    try:
        rc, _, err = run_case(case, w, capsys)
    finally:
        (w / "out").chmod(0o755)
    check_error(rc, err, case)
    assert_unchanged(before, snapshot(w))
