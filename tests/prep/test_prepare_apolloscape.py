"""`grip prepare apolloscape` on the real data, checked against independent plain-Python counts.

The reference side of every test reads the raw text with ``str.split`` and dicts only (no
polars, no grip_lightning.prep code), so a shared bug cannot make both sides agree.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from grip_lightning.prep import apolloscape
from grip_lightning.prep.errors import PrepareError

STEPS = 12  # 6 observed + 6 future
LAST_OBS = 5
SPLITS = ("train", "val", "test")
TEST_FILE = "prediction_test/prediction_test.txt"


# ------------------------------------------------------------------ independent reference
def read_frames(path: Path) -> dict[int, dict[int, tuple[float, float, float]]]:
    """frame -> object -> (x, y, heading), straight from the text."""
    frames: dict[int, dict[int, tuple[float, float, float]]] = defaultdict(dict)
    with open(path) as f:
        for line in f:
            p = line.split()
            if not p:
                continue
            assert len(p) == 10, (path, line)
            frames[int(p[0])][int(p[1])] = (float(p[3]), float(p[4]), float(p[9]))
    return dict(frames)


def frame_order(path: Path) -> list[int]:
    """Distinct frame ids in file order."""
    out: list[int] = []
    with open(path) as f:
        for line in f:
            p = line.split()
            if p and (not out or out[-1] != int(p[0])):
                out.append(int(p[0]))
    return out


def expected_windows(frames: dict[int, dict], stride: int = 1) -> dict[int, tuple[set, set]]:
    """start frame -> (agent ids in s..s+11, agent ids at s+5), for one recording."""
    first, last = min(frames), max(frames)
    out = {}
    for s in range(first, last + 1, stride):
        if s + STEPS - 1 > last or not frames.get(s + LAST_OBS):
            continue
        agents: set[int] = set()
        for f in range(s, s + STEPS):
            agents.update(frames.get(f, {}))
        out[s] = (agents, set(frames[s + LAST_OBS]))
    return out


@pytest.fixture(scope="module")
def raw_train(apollo_raw: Path) -> dict[str, dict]:
    """recording name -> frame -> object -> (x, y, heading)."""
    files = sorted((apollo_raw / "prediction_train").glob("*.txt"))
    assert len(files) == 53
    return {p.name: read_frames(p) for p in files}


@pytest.fixture(scope="module")
def ref_windows(raw_train) -> dict[tuple[str, int], tuple[set, set]]:
    """(recording, start frame) -> (agents, scored agents), stride 1."""
    return {
        (name, s): v for name, fr in raw_train.items() for s, v in expected_windows(fr).items()
    }


# ------------------------------------------------------------------ reading the output
def manifest_of(folder: Path) -> dict:
    return json.loads((folder / "manifest.json").read_text())


def columns(table: pa.Table) -> dict[str, object]:
    """Plain lists / (n, 12) arrays of a contract table."""
    n = table.num_rows

    def steps(name):
        return table.column(name).combine_chunks().flatten().to_numpy(
            zero_copy_only=False).reshape(n, STEPS)

    return {
        "scene_id": table.column("scene_id").to_pylist(),
        "source": table.column("source").to_pylist(),
        "start_frame": table.column("start_frame").to_pylist(),
        "agent_id": table.column("agent_id").to_pylist(),
        "scored": table.column("scored").to_pylist(),
        "x": steps("x"),
        "y": steps("y"),
        "heading": steps("heading"),
        "valid": steps("valid"),
    }


def scenes_of(c: dict) -> dict[tuple[str, int], tuple[set, set]]:
    out: dict[tuple[str, int], tuple[set, set]] = defaultdict(lambda: (set(), set()))
    rows = zip(c["source"], c["start_frame"], c["agent_id"], c["scored"], strict=True)
    for src, sf, aid, sc in rows:
        agents, scored = out[(src, sf)]
        agents.add(aid)
        if sc:
            scored.add(aid)
    return dict(out)


def window_keys(table: pa.Table) -> set[tuple[str, int]]:
    src, sf = table.column("source").to_pylist(), table.column("start_frame").to_pylist()
    return set(zip(src, sf, strict=True))


def check_positions(c: dict, raw: dict[str, dict], split: str) -> None:
    """Every valid step is the raw row of (source, start+t, agent); invalid steps have none."""
    n = len(c["agent_id"])
    ex = np.full((n, STEPS, 3), np.nan)
    ev = np.zeros((n, STEPS), dtype=bool)
    rows = zip(c["source"], c["start_frame"], c["agent_id"], strict=True)
    for i, (src, sf, aid) in enumerate(rows):
        frames = raw[src]
        for t in range(STEPS):
            row = frames.get(sf + t, {}).get(aid)
            if row is not None:
                ex[i, t] = row
                ev[i, t] = True
    bad = np.argwhere(c["valid"] != ev)
    assert not len(bad), f"{split}: valid mask differs from raw rows at (row, step) {bad[:5]}"
    for k, name in enumerate(("x", "y", "heading")):
        got = c[name]
        want = ex if name != "heading" else ex.astype(np.float32)  # positions: float64, exact
        assert np.isnan(got[~ev]).all(), f"{split}: {name} not NaN at an invalid step"
        diff = np.argwhere(got[ev] != want[..., k][ev])
        assert not len(diff), f"{split}: {name} != raw ({want.dtype}) at {diff[:5].ravel()}"


def check_order(c: dict, split: str) -> None:
    """Rows sorted by scene_id, one block per scene; scored first, then agent_id."""
    sid = c["scene_id"]
    assert sid == sorted(sid), f"{split}: rows not sorted by scene_id"
    keys = list(zip(sid, [not s for s in c["scored"]], c["agent_id"], strict=True))
    ordered = all(a < b for a, b in zip(keys, keys[1:], strict=False))
    assert ordered, f"{split}: agents not scored-first then by agent_id"
    per_scene = defaultdict(set)
    for s, src, sf in zip(sid, c["source"], c["start_frame"], strict=True):
        per_scene[s].add((src, sf))
    assert all(len(v) == 1 for v in per_scene.values()), f"{split}: scene with two windows"
    assert (np.asarray(c["scored"]) == c["valid"][:, LAST_OBS]).all()


# ------------------------------------------------------------------ 1. counts
def test_window_and_agent_counts_match_independent_count(prepared_apollo, raw_train, ref_windows):
    m = manifest_of(prepared_apollo)
    rec = m["recordings"]
    assert sorted(sum(rec.values(), [])) == sorted(raw_train), "recordings lost or repeated"
    for split in SPLITS:
        want = {k: v for k, v in ref_windows.items() if k[0] in rec[split]}
        table = pq.read_table(prepared_apollo / f"{split}.parquet")
        got = scenes_of(columns(table))
        assert set(got) == set(want), f"{split}: window start frames differ"
        for key in want:
            assert got[key][0] == want[key][0], f"{split} {key}: agents differ"
            assert got[key][1] == want[key][1], f"{split} {key}: scored agents differ"
        counts = m["splits"][split]
        assert counts["scenes"] == len(want)
        assert counts["agents"] == sum(len(a) for a, _ in want.values()) == table.num_rows
        assert counts["scored_agents"] == sum(len(s) for _, s in want.values())
        assert counts["max_agents_per_scene"] == max(len(a) for a, _ in want.values())
    # the totals of the real data (a guard against the reference itself drifting)
    assert len(ref_windows) == sum(m["splits"][s]["scenes"] for s in SPLITS) == 5010


# ------------------------------------------------------------------ 2. positions
def test_every_stored_position_is_its_raw_row(prepared_apollo, raw_train):
    scene_ids: list[int] = []
    for split in SPLITS:
        table = pq.read_table(prepared_apollo / f"{split}.parquet")
        assert table.schema.field("x").type == pa.list_(pa.float64(), STEPS)
        c = columns(table)
        check_order(c, split)
        check_positions(c, raw_train, split)
        scene_ids += sorted(set(c["scene_id"]))
    assert len(scene_ids) == len(set(scene_ids)), "a scene_id is used in two splits"


# ------------------------------------------------------------------ 3. splits
def test_each_agents_size_is_its_raw_row_at_its_latest_observed_step(prepared_apollo,
                                                                    apollo_raw):
    """length / width: the raw object_length / object_width of the agent's row at its
    latest observed step (else its first step seen), read from the text independently."""
    sizes: dict[tuple[str, int, int], tuple[float, float]] = {}
    for path in sorted((apollo_raw / "prediction_train").glob("*.txt")):
        with open(path) as f:
            for line in f:
                p = line.split()
                if p:
                    sizes[(path.name, int(p[0]), int(p[1]))] = (float(p[6]), float(p[7]))
    for split in SPLITS:
        table = pq.read_table(prepared_apollo / f"{split}.parquet")
        assert table.schema.field("length").type == pa.float32()
        c = columns(table)
        got = np.stack([table.column(n).to_numpy() for n in ("length", "width")], axis=1)
        for i, (src, sf, aid) in enumerate(zip(c["source"], c["start_frame"], c["agent_id"],
                                               strict=True)):
            seen = np.flatnonzero(c["valid"][i])
            observed = seen[seen <= LAST_OBS]
            t = observed[-1] if len(observed) else seen[0]
            want = np.float32(sizes[(src, sf + int(t), aid)])
            assert (got[i] == want).all(), (split, src, sf, aid, got[i], want)


def test_by_file_split_is_disjoint_and_seeded(prepared_apollo, raw_train, apollo_raw, tmp_path):
    rec = manifest_of(prepared_apollo)["recordings"]
    names = sorted(raw_train)
    assert {s: len(v) for s, v in rec.items()} == {"train": 40, "val": 5, "test": 8}
    for a in SPLITS:
        for b in SPLITS:
            if a < b:
                assert not set(rec[a]) & set(rec[b]), f"a recording is in {a} and {b}"
    # every window of a recording lands in that recording's split
    for split in SPLITS:
        srcs = set(pq.read_table(prepared_apollo / f"{split}.parquet").column("source").to_pylist())
        assert srcs == set(rec[split])

    seed0 = apolloscape.assign_splits(names, apolloscape.Options(seed=0))
    assert apolloscape.assign_splits(names[::-1], apolloscape.Options(seed=0)) == seed0
    assert {s: sorted(n for n, v in seed0.items() if v == s) for s in SPLITS} == rec
    seed1 = apolloscape.assign_splits(names, apolloscape.Options(seed=1))
    assert seed1 != seed0

    m1 = apolloscape.prepare(apollo_raw, tmp_path, apolloscape.Options(seed=1), progress=False)
    assert m1["recordings"] == {s: sorted(n for n, v in seed1.items() if v == s) for s in SPLITS}
    assert m1["recordings"] != rec
    assert m1["fingerprint"] != manifest_of(prepared_apollo)["fingerprint"]


def test_grip_split_interleaves_windows_and_leaks(apollo_raw, ref_windows, tmp_path):
    m = apolloscape.prepare(apollo_raw, tmp_path, apolloscape.Options(split="grip"),
                            progress=False)
    folder = tmp_path / "apolloscape"
    want: dict[str, set] = {s: set() for s in SPLITS}
    by_rec = defaultdict(list)
    for name, s in ref_windows:
        by_rec[name].append(s)
    for name, starts in by_rec.items():
        for k, s in enumerate(sorted(starts)):
            # every 5th window held out, alternately val and test
            split = ("val" if (k // 5) % 2 == 0 else "test") if k % 5 == 4 else "train"
            want[split].add((name, s))
    for split in SPLITS:
        table = pq.read_table(folder / f"{split}.parquet")
        assert window_keys(table) == want[split], f"grip {split}: windows differ"
        assert m["splits"][split]["scenes"] == len(want[split])
    rec = m["recordings"]
    # the documented leak: held-out windows come from recordings train also uses
    assert set(rec["val"]) <= set(rec["train"]) and set(rec["test"]) <= set(rec["train"])
    assert len(rec["train"]) == 53
    assert len(want["val"]) + len(want["test"]) == pytest.approx(len(ref_windows) / 5, abs=53)


# ------------------------------------------------------------------ 4. submit
def test_submit_split_is_the_official_test_input(prepared_apollo, apollo_raw):
    path = apollo_raw / TEST_FILE
    raw = read_frames(path)
    order = frame_order(path)
    assert len(order) == len(set(order)) == 2490
    seqs = [order[i : i + 6] for i in range(0, len(order), 6)]
    table = pq.read_table(prepared_apollo / "submit.parquet")
    c = columns(table)
    check_order(c, "submit")
    check_positions(c, {"prediction_test.txt": raw}, "submit")
    assert set(c["source"]) == {"prediction_test.txt"}
    scenes: dict[int, tuple[int, set, set]] = {}
    rows = zip(c["scene_id"], c["start_frame"], c["agent_id"], c["scored"], strict=True)
    for sid, sf, aid, sc in rows:
        _, agents, scored = scenes.setdefault(sid, (sf, set(), set()))
        assert scenes[sid][0] == sf
        agents.add(aid)
        if sc:
            scored.add(aid)
    assert sorted(scenes) == list(range(415))
    for sid, seq in enumerate(seqs):
        sf, agents, scored = scenes[sid]
        assert [sf + t for t in range(6)] == seq, f"scene {sid}: observed frames != raw"
        assert agents == set().union(*(raw[f] for f in seq))
        assert scored == set(raw[seq[-1]])
    assert not c["valid"][:, 6:].any(), "submit has future steps"
    assert np.isnan(c["x"][:, 6:]).all() and np.isnan(c["y"][:, 6:]).all()
    assert manifest_of(prepared_apollo)["splits"]["submit"]["scenes"] == 415


# ------------------------------------------------------------------ 5. idempotent
def snapshot(folder: Path) -> dict[str, bytes]:
    """Relative path -> bytes of every file under ``folder`` (empty when it is absent)."""
    if not folder.exists():
        return {}
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def mtimes(folder: Path) -> dict[str, int]:
    return {p.name: p.stat().st_mtime_ns for p in [folder, *folder.iterdir()]}


def test_prepare_is_reproducible_and_skips_when_up_to_date(
    prepared_apollo, apollo_raw, raw_train, tmp_path
):
    m = apolloscape.prepare(apollo_raw, tmp_path, progress=False)
    folder = tmp_path / "apolloscape"
    assert m["skipped"] is False
    first = snapshot(prepared_apollo)
    assert set(first) == {"manifest.json", *(f"{s}.parquet" for s in (*SPLITS, "submit"))}
    assert snapshot(folder) == first, "two prepares gave different bytes"

    before = mtimes(folder)
    again = apolloscape.prepare(apollo_raw, tmp_path, progress=False)
    assert again["skipped"] is True
    assert again["fingerprint"] == m["fingerprint"]
    assert mtimes(folder) == before, "an up-to-date prepare rewrote files"
    assert sorted(os.listdir(tmp_path)) == ["apolloscape"]

    m2 = apolloscape.prepare(apollo_raw, tmp_path, apolloscape.Options(stride=2),
                             progress=False)
    assert m2["skipped"] is False and m2["options"]["stride"] == 2
    assert manifest_of(folder)["fingerprint"] == m2["fingerprint"] != m["fingerprint"]
    assert sorted(os.listdir(tmp_path)) == ["apolloscape"], "temp folders left behind"
    n1 = sum(m["splits"][s]["scenes"] for s in SPLITS)
    n2 = sum(m2["splits"][s]["scenes"] for s in SPLITS)
    want2 = sum(len(expected_windows(fr, stride=2)) for fr in raw_train.values())
    assert n2 == want2
    assert n2 == pytest.approx(n1 / 2, abs=53)  # at most one window per recording off
    starts = pq.read_table(folder / "train.parquet").column("start_frame").to_pylist()
    firsts = {name: min(fr) for name, fr in raw_train.items()}
    srcs = pq.read_table(folder / "train.parquet").column("source").to_pylist()
    assert all((s - firsts[src]) % 2 == 0 for s, src in zip(starts, srcs, strict=True))


def test_changed_or_damaged_output_is_rebuilt(apollo_raw_copy, tmp_path):
    raw = apollo_raw_copy(tmp_path / "raw", SMALL)
    out = tmp_path / "out"
    folder = out / "apolloscape"
    m = apolloscape.prepare(raw, out, progress=False)
    assert apolloscape.prepare(raw, out, progress=False)["skipped"] is True
    (folder / "val.parquet").unlink()
    assert apolloscape.prepare(raw, out, progress=False)["skipped"] is False
    assert (folder / "val.parquet").is_file()
    assert apolloscape.prepare(raw, out, progress=False, force=True)["skipped"] is False
    # an edited raw value changes the fingerprint
    p = raw / "prediction_train" / SMALL[0]
    lines = p.read_text().splitlines(keepends=True)
    f = lines[0].split()
    f[3] = str(float(f[3]) + 1.0)
    lines[0] = " ".join(f) + "\n"
    p.write_text("".join(lines))
    m3 = apolloscape.prepare(raw, out, progress=False)
    assert m3["skipped"] is False and m3["fingerprint"] != m["fingerprint"]


# ------------------------------------------------------------------ 6. bad input via the CLI
#: Three real recordings; the second one is the one corrupted.
SMALL = ["result_9048_1_frame.txt", "result_9048_3_frame.txt", "result_9048_4_frame.txt"]
BAD = "prediction_train/" + SMALL[1]
LINE = 57  # a line in the middle of the recording (frame > 0)


def _edit_field(rel: str, line: int, index: int, value: str):
    def corrupt(raw: Path):
        p = raw / rel
        lines = p.read_text().splitlines(keepends=True)
        f = lines[line - 1].split()
        f[index] = value
        lines[line - 1] = " ".join(f) + "\n"
        p.write_text("".join(lines))
        return p, line
    return corrupt


def _drop_last_field(raw: Path):
    p = raw / BAD
    lines = p.read_text().splitlines(keepends=True)
    lines[LINE - 1] = " ".join(lines[LINE - 1].split()[:-1]) + "\n"
    p.write_text("".join(lines))
    return p, LINE


def _duplicate(raw: Path):
    """Repeat line LINE as the last row of its frame (not adjacent to the original)."""
    p = raw / BAD
    lines = p.read_text().splitlines(keepends=True)
    frame = lines[LINE - 1].split()[0]
    last = max(i for i, ln in enumerate(lines) if ln.split()[0] == frame)  # 0-based
    assert last > LINE - 1
    lines.insert(last + 1, lines[LINE - 1])
    p.write_text("".join(lines))
    return p, last + 2


def _two_duplicates(raw: Path):
    """Line 1 repeated, then line 2 repeated: the first repeat (of line 1) is reported."""
    p = raw / BAD
    lines = p.read_text().splitlines(keepends=True)
    assert lines[0].split()[0] == lines[1].split()[0] == lines[2].split()[0]
    lines[2:2] = [lines[0], lines[1]]
    p.write_text("".join(lines))
    return p, 3


def _empty(raw: Path):
    p = raw / BAD
    p.write_text("")
    return p, None


def _backwards(raw: Path):
    p = raw / BAD
    lines = p.read_text().splitlines(keepends=True)
    prev = int(lines[LINE - 2].split()[0])
    assert prev >= 1
    return _edit_field(BAD, LINE, 0, str(prev - 1))(raw)


def _blank_lines_then_bad(raw: Path):
    """Blank lines still count: the bad row keeps the number an editor shows."""
    p = raw / BAD
    p.write_text("\n  \n" + p.read_text())
    return _edit_field(BAD, LINE + 2, 4, "1,5")(raw)


def _test_file_missing_frame(raw: Path):
    p = raw / TEST_FILE
    lines = p.read_text().splitlines(keepends=True)
    frame = lines[0].split()[0]
    p.write_text("".join(ln for ln in lines if ln.split()[0] != frame))
    return p, None


def _replace_bytes(line: int, edit):
    """Corrupt line ``line`` of BAD at the byte level (what a text editor cannot write)."""
    def corrupt(raw: Path):
        p = raw / BAD
        lines = p.read_bytes().split(b"\n")
        lines[line - 1] = edit(lines[line - 1])
        p.write_bytes(b"\n".join(lines))
        return p, line
    return corrupt


#: Bytes of a binary file, no newline among them (so the whole run is one line).
GARBAGE = random.Random(0).randbytes(3000).replace(b"\n", b"")


def _no_train_folder(raw: Path):
    shutil.rmtree(raw / "prediction_train")
    return raw, None


BAD_INPUTS = {
    "wrong column count": (_drop_last_field, "expected 10 whitespace-separated fields (frame_id "
                           "object_id object_type x y z length width height heading), got 9"),
    "non-numeric": (_edit_field(BAD, LINE, 3, "abc"),
                    "column x is not a number: 'abc' (expected a finite number)"),
    "nan": (_edit_field(BAD, LINE, 4, "nan"),
            "column y is NaN or infinite: 'nan' (expected a finite number)"),
    "infinite": (_edit_field(BAD, LINE, 9, "-inf"), "column heading is NaN or infinite: '-inf'"),
    "non-integer frame": (_edit_field(BAD, LINE, 0, "3.5"),
                          "column frame_id must be an integer, got '3.5'"),
    "unknown object type": (_edit_field(BAD, LINE, 2, "7"),
                            "unknown object_type 7 (expected 1..5)"),
    "duplicate row": (_duplicate, "duplicate row for frame"),
    "two duplicates": (_two_duplicates, "(expected one row per frame and object)"),
    "empty file": (_empty, "file is empty (expected rows of frame_id object_id"),
    "frame ids backwards": (_backwards, "goes backwards (expected non-decreasing frame ids)"),
    "blank lines counted": (_blank_lines_then_bad, "column y is not a number: '1,5'"),
    "bad row in test file": (_edit_field(TEST_FILE, 1000, 3, "x1"),
                             "column x is not a number: 'x1'"),
    "test file sequence": (_test_file_missing_frame,
                           "2489 distinct frame ids is not a multiple of 6 (expected sequences "
                           "of 6 observed frames)"),
    "binary garbage": (_replace_bytes(LINE, lambda _: GARBAGE),
                       "is not UTF-8 text (expected text: rows of frame_id object_id"),
    "latin-1 byte": (_replace_bytes(LINE, lambda b: b[:-1] + b"\xe9"),
                     "is not UTF-8 text"),
    "separator-like byte in line 1": (_replace_bytes(1, lambda b: b.replace(b" ", b"\x1f", 1)),
                                      "expected 10 whitespace-separated fields"),
    "negative length": (_edit_field(BAD, LINE, 6, "-4.2"),
                        "object_length -4.2, object_width"),
    "object id 1e30": (_edit_field(BAD, LINE, 1, "1e30"),
                       "column object_id is out of range: '1e30' (expected an integer within"),
    "no prediction_train": (_no_train_folder, "prediction_train/result_*_frame.txt (from "
                            "prediction_train.zip)"),
}


@pytest.fixture(scope="module")
def small_raw(apollo_raw_copy, tmp_path_factory) -> Path:
    return apollo_raw_copy(tmp_path_factory.mktemp("small") / "raw", SMALL)


@pytest.fixture(scope="module")
def small_good_out(small_raw, tmp_path_factory) -> Path:
    """An earlier good output (``OUT/apolloscape``) prepared from the uncorrupted copy."""
    out = tmp_path_factory.mktemp("good") / "out"
    apolloscape.prepare(small_raw, out, progress=False)
    return out


def closed_url() -> str:
    """A local URL nothing listens on, so a download fails at once."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"http://127.0.0.1:{port}/"


def grip_command() -> list[str]:
    script = Path(sys.executable).with_name("grip")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "grip_lightning.cli"]


def check_error_line(err: str, path: Path, line: int | None, expected: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, f"expected one error line, got: {err!r}"
    msg = lines[0]
    assert msg.startswith("grip: error: "), msg
    if line is not None:
        assert f"{path}:{line}: " in msg, f"wrong file or line number: {msg}"
    else:
        assert str(path) in msg, msg
    assert expected in msg, msg
    return msg


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_fails_with_file_line_and_leaves_output_alone(
    case, small_raw, small_good_out, tmp_path, capsys
):
    from grip_lightning.cli.main import main

    corrupt, expected = BAD_INPUTS[case]
    raw = tmp_path / "raw"
    shutil.copytree(small_raw, raw, copy_function=shutil.copyfile)
    path, line = corrupt(raw)
    url = closed_url()
    argv = ["prepare", "apolloscape", "--raw", str(raw), "--quiet", "--url", url]

    # 1) a fresh --out: not created
    out = tmp_path / "out"
    assert main([*argv, "--out", str(out)]) == 2
    check_error_line(capsys.readouterr().err, path, line, expected)
    assert not out.exists(), "a failed prepare created its output folder"

    # 2) an --out holding an earlier good output: byte-for-byte intact, nothing left over
    out2 = tmp_path / "out2"
    shutil.copytree(small_good_out, out2)
    before = snapshot(out2)
    assert main([*argv, "--out", str(out2)]) == 2
    msg = check_error_line(capsys.readouterr().err, path, line, expected)
    assert snapshot(out2) == before
    assert os.listdir(out2) == ["apolloscape"], "temp folders left in --out"
    assert sorted(os.listdir(tmp_path)) == ["out2", "raw"], "download temp left beside --raw"
    if case == "no prediction_train":  # the offline message: where to put which files
        assert url in msg and f"{raw}/prediction_test/prediction_test.txt" in msg
        assert not (raw / "prediction_train").exists()


def test_bad_input_through_a_real_subprocess(small_raw, small_good_out, tmp_path):
    raw = tmp_path / "raw"
    shutil.copytree(small_raw, raw, copy_function=shutil.copyfile)
    path, line = _edit_field(BAD, LINE, 4, "nan")(raw)
    out = tmp_path / "out"
    shutil.copytree(small_good_out, out)
    before = snapshot(out)
    r = subprocess.run(
        [*grip_command(), "prepare", "apolloscape", "--raw", str(raw), "--out", str(out),
         "--quiet"],
        capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 2, (r.returncode, r.stderr)
    check_error_line(r.stderr, path, line, "column y is NaN or infinite: 'nan'")
    assert r.stdout == ""
    assert snapshot(out) == before
    assert os.listdir(out) == ["apolloscape"]


def test_cli_writes_then_reports_up_to_date(small_raw, tmp_path, capsys):
    from grip_lightning.cli.main import main

    argv = ["prepare", "apolloscape", "--raw", str(small_raw), "--out", str(tmp_path), "--quiet"]
    assert main(argv) == 0
    first = capsys.readouterr().out
    assert "written in" in first and "submit" in first and "415 scenes" in first
    assert main(argv) == 0
    assert "up to date" in capsys.readouterr().out
    assert main([*argv, "--stride", "2"]) == 0
    assert "written in" in capsys.readouterr().out
    assert manifest_of(tmp_path / "apolloscape")["options"]["stride"] == 2


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        (["--stride", "0"], "--stride must be >= 1, got 0"),
        (["--val_frac", "1.5"], "--val_frac must be in [0, 1), got 1.5"),
        (["--val_frac", "0.5", "--test_frac", "0.5"], "--val_frac + --test_frac must be < 1"),
        (["--val_frac", "0.3", "--test_frac", "0.5"], "3 recording(s) are too few"),
    ],
)
def test_bad_options_exit_2(extra, expected, small_raw, tmp_path, capsys):
    from grip_lightning.cli.main import main

    out = tmp_path / "out"
    argv = ["prepare", "apolloscape", "--raw", str(small_raw), "--out", str(out), "--quiet"]
    assert main([*argv, *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("grip: error: ") and expected in err and "\n" not in err
    assert not out.exists()


def test_missing_test_file_is_named(small_raw, tmp_path):
    raw = tmp_path / "raw"
    shutil.copytree(small_raw, raw, copy_function=shutil.copyfile)
    (raw / TEST_FILE).unlink()
    with pytest.raises(PrepareError, match="prediction_test.txt: file not found"):
        apolloscape.prepare(raw, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()
