"""`grip prepare ngsim`: the real US-101 subset, and hand-made raw files (18 columns, feet).

The reference side reads the files with ``csv`` / ``str.split`` and dicts only (no polars, no
grip_lightning.prep code), so a shared bug cannot make both sides agree.
"""

from __future__ import annotations

import csv
import gzip
import json
import math
import os
import random
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from contract_rows import load_contract_rows

from grip_lightning.prep import ngsim
from grip_lightning.prep.errors import PrepareError
from grip_lightning.prep.scenes import SCHEMA_VERSION

SHARED_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
SUBSET = SHARED_DATA / "ngsim_us101_subset" / "us101_subset.csv.gz"
SPLITS = ("train", "val", "test")
STEPS, LAST_OBS = 40, 14
HALF = 90 * 0.3048  # 27.432 m
SPACING = 2 * HALF
TOL = 1e-4  # float32 positions vs float64 thresholds


# ------------------------------------------------------------------ independent reference
def read_subset(path: Path) -> dict[int, dict[int, dict[int, tuple[float, float]]]]:
    """period offset (Global_Time - 100 Frame_ID) -> frame -> vehicle -> (x, y), metres."""
    out: dict[int, dict[int, dict[int, tuple[float, float]]]] = defaultdict(
        lambda: defaultdict(dict))
    with gzip.open(path, "rt", newline="") as f:
        for row in csv.DictReader(f):
            frame = int(row["Frame_ID"])
            off = int(row["Global_Time"]) - 100 * frame
            out[off][frame][int(row["Vehicle_ID"])] = (
                float(row["local_x(m)"]), float(row["local_y(m)"]))
    return {k: dict(v) for k, v in out.items()}


load = load_contract_rows


def scenes_of(c: dict) -> dict[int, list[int]]:
    """scene_id -> row indices in slot order."""
    out: dict[int, list[int]] = defaultdict(list)
    for i, s in enumerate(c["scene_id"]):
        out[s].append(i)
    return dict(out)


def manifest_of(folder: Path) -> dict:
    return json.loads((folder / "manifest.json").read_text())


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def grip_command() -> list[str]:
    script = Path(sys.executable).with_name("grip")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "grip_lightning.cli"]


# ------------------------------------------------------------------ fixtures (real data)
@pytest.fixture(scope="module")
def subset() -> Path:
    if not SUBSET.is_file():
        if os.environ.get("CI"):
            pytest.fail(f"CI: real NGSIM subset missing at {SUBSET}")
        pytest.skip(f"real NGSIM subset not found at {SUBSET} (expected ../shared/data)")
    return SUBSET


@pytest.fixture(scope="module")
def raw(subset) -> dict[str, dict[int, dict[int, tuple[float, float]]]]:
    """source name -> frame -> vehicle -> (x, y); periods in time order are .p1, .p2, .p3."""
    periods = read_subset(subset)
    return {f"us101_subset.p{k + 1}": periods[off] for k, off in enumerate(sorted(periods))}


@pytest.fixture(scope="module")
def prepared(subset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ngsim")
    ngsim.prepare(subset, out, progress=False)
    return out / "ngsim"


@pytest.fixture(scope="module")
def tables(prepared) -> dict[str, dict]:
    return {s: load(prepared, s) for s in SPLITS}


def reference_ranges(frames: dict[int, dict]) -> dict[str, tuple[int, int]]:
    first, last = min(frames), max(frames)
    n = last - first + 1
    a, b = first + round(0.65 * n), first + round(0.75 * n)
    return {"train": (first, a - 1), "val": (a, b - 1), "test": (b, last)}


def reference_scenes(frames: dict[int, dict], ranges, stride_frames: int = 50):
    """(split, start frame, centre) -> members, by the documented rule, in plain Python."""
    first = min(frames)
    out = {}
    for split, (a, b) in ranges.items():
        s = a + (a - first) % 2  # first frame of the period's parity at or after a
        while s + 2 * (STEPS - 1) <= b:
            at = frames.get(s + 2 * LAST_OBS, {})
            cand = sorted(
                (y, v) for v, (_, y) in at.items()
                if all(v in frames.get(s + 2 * t, {}) for t in range(LAST_OBS, STEPS))
            )
            last_y = None
            for y, v in cand:
                if last_y is None or y - last_y >= SPACING:
                    last_y = y
                    out[(split, s, v)] = {u for u, (_, yu) in at.items() if abs(yu - y) <= HALF}
            s += stride_frames
    return out


# ------------------------------------------------------------------ 1. manifest and periods
def test_manifest_protocol_and_periods(prepared, raw, tables):
    m = manifest_of(prepared)
    assert (m["history"], m["future"], m["dt_seconds"]) == (15, 25, 0.2)
    assert m["center_column"] is True and m["dataset"] == "ngsim"
    assert sorted(m["periods"]) == sorted(raw)
    for src, frames in raw.items():
        p = m["periods"][src]
        assert p["frames"] == [min(frames), max(frames)]
        assert p["rows"] == sum(len(v) for v in frames.values())
        phase = min(frames) % 2
        assert p["phase"] == phase
        # resampling keeps exactly the rows at frame ids of the period's parity
        assert p["rows_5hz"] == sum(len(v) for f, v in frames.items() if f % 2 == phase)
        assert p["units"] == "m" and p["units_from"] == "header"
    for s in SPLITS:
        assert m["splits"][s]["scenes"] == len(set(tables[s]["scene_id"])) > 0


# ------------------------------------------------------------------ 2. scenes
def test_scenes_follow_the_centre_rule_exactly(prepared, raw, tables):
    m = manifest_of(prepared)
    for split in SPLITS:
        c = tables[split]
        got = {}
        for rows in scenes_of(c).values():
            i0 = rows[0]
            assert c["center"][i0], "the centre is not slot 0"
            assert sum(c["center"][i] for i in rows) == 1
            assert c["valid"][i0, LAST_OBS:].all(), "centre without a complete future"
            yc = c["y"][i0, LAST_OBS]
            for i in rows:
                assert c["valid"][i, LAST_OBS] and c["scored"][i]
                assert abs(c["y"][i, LAST_OBS] - yc) <= HALF + TOL
            assert [c["agent_id"][i] for i in rows[1:]] == sorted(c["agent_id"][i]
                                                                 for i in rows[1:])
            key = (c["source"][i0], split, c["start_frame"][i0], c["agent_id"][i0])
            got[key] = {c["agent_id"][i] for i in rows}
        want = {}
        for src, frames in raw.items():
            ranges = {k: tuple(v) for k, v in m["periods"][src]["splits"].items()}
            assert ranges == reference_ranges(frames)
            for (sp, s, v), members in reference_scenes(frames, ranges).items():
                if sp == split:
                    want[(src, sp, s, v)] = members
        assert set(got) == set(want), f"{split}: centres differ"
        assert got == want, f"{split}: scene members differ"


def test_centres_at_one_start_do_not_overlap(tables):
    n_multi = 0
    for c in tables.values():
        by_start = defaultdict(list)
        for rows in scenes_of(c).values():
            i0 = rows[0]
            by_start[(c["source"][i0], c["start_frame"][i0])].append(c["y"][i0, LAST_OBS])
        for ys in by_start.values():
            ys.sort()
            n_multi += len(ys) > 1
            assert all(b - a >= SPACING - TOL for a, b in zip(ys, ys[1:], strict=False))
    assert n_multi > 100, "expected many starts with several centres"


def test_splits_stay_inside_their_frame_ranges(prepared, raw, tables):
    m = manifest_of(prepared)
    for src, frames in raw.items():
        ranges = m["periods"][src]["splits"]
        first, last = min(frames), max(frames)
        # test is the last quarter of the period by frame range
        assert ranges["test"][1] == last
        assert ranges["test"][0] - first == round(0.75 * (last - first + 1))
        latest = {}
        for split in SPLITS:
            a, b = ranges[split]
            starts = [sf for sf, s in zip(tables[split]["start_frame"], tables[split]["source"],
                                          strict=True) if s == src]
            assert starts, f"{src} {split}: no scenes"
            assert all(a <= sf and sf + 2 * (STEPS - 1) <= b for sf in starts)
            assert all((sf - first) % 2 == 0 for sf in starts), "start off the 5 Hz grid"
            latest[split] = (min(starts), max(starts))
        assert latest["train"][1] < latest["val"][0] <= latest["val"][1] < latest["test"][0]


def test_positions_are_the_raw_metres_every_second_frame(raw, tables):
    for split, c in tables.items():
        n = len(c["agent_id"])
        ex = np.full((n, STEPS, 2), np.nan)
        ev = np.zeros((n, STEPS), dtype=bool)
        rows = zip(c["source"], c["start_frame"], c["agent_id"], strict=True)
        for i, (src, sf, v) in enumerate(rows):
            for t in range(STEPS):
                r = raw[src].get(sf + 2 * t, {}).get(v)
                if r is not None:
                    ex[i, t], ev[i, t] = r, True
        assert (c["valid"] == ev).all(), f"{split}: valid differs from the raw rows"
        for k, name in enumerate(("x", "y")):
            assert np.isnan(c[name][~ev]).all()
            assert (c[name][ev] == ex[..., k][ev]).all(), split  # float64: exact
        assert np.isnan(c["heading"]).all()
        assert set(c["agent_type"]) == {1}  # no v_Class column: all autos
    # one sampled vehicle and frame, spelled out
    c = tables["test"]
    i = len(c["agent_id"]) // 2
    src, sf, v = c["source"][i], c["start_frame"][i], c["agent_id"][i]
    t = int(np.flatnonzero(c["valid"][i])[0])
    assert c["x"][i, t] == raw[src][sf + 2 * t][v][0]
    assert c["y"][i, t] == raw[src][sf + 2 * t][v][1]


def test_a_gap_in_a_track_gives_invalid_steps(subset, tables, tmp_path):
    c = tables["train"]
    # a non-centre member present at all 40 steps (its candidacy does not change the picks)
    pick = next(
        rows[k] for rows in scenes_of(c).values() for k in range(1, len(rows))
        if c["valid"][rows[k]].all()
    )
    src, sf, v = c["source"][pick], c["start_frame"][pick], c["agent_id"][pick]
    centre = next(rows[0] for rows in scenes_of(c).values() if pick in rows)
    gap = range(sf + 2 * 20, sf + 2 * 23)  # steps 20..22 (and the odd frames between)
    with gzip.open(subset, "rt") as f:
        lines = f.read().splitlines(keepends=True)
    keep = [ln for ln in lines[1:] if not (int(ln.split(",")[0]) == v
                                          and int(ln.split(",")[1]) in gap)]
    assert len(keep) == len(lines) - 1 - len(gap)
    p = tmp_path / "us101_subset.csv"
    p.write_text(lines[0] + "".join(keep))
    ngsim.prepare(p, tmp_path / "out", progress=False)
    c2 = load(tmp_path / "out" / "ngsim", "train")
    scene = next(rows for rows in scenes_of(c2).values()
                 if c2["source"][rows[0]] == src and c2["start_frame"][rows[0]] == sf
                 and c2["agent_id"][rows[0]] == c["agent_id"][centre])
    j = next(i for i in scene if c2["agent_id"][i] == v)
    want = np.ones(STEPS, dtype=bool)
    want[20:23] = False
    assert (c2["valid"][j] == want).all()
    assert np.isnan(c2["x"][j, 20:23]).all() and np.isnan(c2["y"][j, 20:23]).all()
    assert (c2["y"][j][want] == c["y"][pick][want]).all()


# ------------------------------------------------------------------ hand-made raw files
def synthetic_rows(t0: int = 1113433135300, first: int = 11, frames: int = 1200,
                   vehicles: range = range(1, 41), unit: float = 1.0) -> list[list[str]]:
    """Raw NGSIM rows (18 fields as text), feet unless ``unit`` (metres per unit) changes it,
    sorted by vehicle then frame as the published files are."""
    rows = []
    for v in vehicles:
        lane = v % 6 + 1
        enter = first + (v * 37) % 900
        speed = 40 + v % 7  # ft/s
        for f in range(enter, min(enter + 300 + v % 5 * 20, first + frames)):
            x = (12 * (lane - 0.5) + 0.3 * math.sin(f / 50 + v)) * unit
            y = ((f - enter) * speed / 10 + (v % 3) * 20) * unit
            rows.append([
                str(v), str(f), "400", str(t0 + 100 * f), f"{x:.3f}", f"{y:.3f}",
                "6451203.729", "1873252.549", f"{15 * unit:.1f}", f"{6.4 * unit:.2f}",
                str(1 + v % 3), f"{speed:.2f}", "0.00", str(lane), "0", "0", "0.00", "0.00",
            ])
    return rows


def write_raw(path: Path, rows: list[list[str]]) -> Path:
    path.write_text("".join("  ".join(r) + "\n" for r in rows))
    return path


CSV_HEADER = ["VEHICLE_ID", "frame_id", "Total_Frames", "global_time", "local_x", "LOCAL_Y",
              "Global_X", "Global_Y", "v_length", "v_Width", "V_CLASS", "v_Vel", "v_Acc",
              "lane_id", "Preceding", "Following", "Space_Headway", "Time_Headway"]


def write_csv(path: Path, rows: list[list[str]], header: list[str] = CSV_HEADER) -> Path:
    path.write_text(",".join(header) + "\n" + "".join(",".join(r) + "\n" for r in rows))
    return path


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("synth")
    write_raw(d / "trajectories-0400-0415.txt", synthetic_rows())
    return d / "trajectories-0400-0415.txt"


@pytest.fixture(scope="module")
def synth_good_out(synth, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("good")
    ngsim.prepare(synth, out, progress=False)
    return out


def test_raw_feet_become_metres_and_csv_reads_the_same(synth, synth_good_out, tmp_path):
    rows = synthetic_rows()
    pos = {(int(r[0]), int(r[1])): (float(r[4]), float(r[5])) for r in rows}
    vclass = {int(r[0]): int(r[10]) for r in rows}
    m = manifest_of(synth_good_out / "ngsim")
    assert m["periods"]["trajectories-0400-0415"]["units_from"] == "format"
    c = load(synth_good_out / "ngsim", "train")
    assert len(c["agent_id"]) > 20
    for i, (sf, v) in enumerate(zip(c["start_frame"], c["agent_id"], strict=True)):
        assert c["agent_type"][i] == {1: 4, 2: 1, 3: 2}[vclass[v]]
        for t in np.flatnonzero(c["valid"][i]):
            x, y = pos[(v, sf + 2 * t)]
            assert c["x"][i, t] == x * 0.3048
            assert c["y"][i, t] == y * 0.3048
            assert math.isclose(c["y"][i, t], y / 3.28084, rel_tol=1e-6)
    # the same rows as a CSV export with the names in other capitalisations, gz-compressed
    plain = write_csv(tmp_path / "trajectories-0400-0415.csv", rows)
    gz = tmp_path / "export" / "trajectories-0400-0415.csv.gz"
    gz.parent.mkdir()
    gz.write_bytes(gzip.compress(plain.read_bytes()))
    m2 = ngsim.prepare(gz, tmp_path / "out", progress=False)
    assert m2["periods"]["trajectories-0400-0415"]["units_from"] == "checks"  # no suffix
    for split in SPLITS:
        a = load(synth_good_out / "ngsim", split)
        b = load(tmp_path / "out" / "ngsim", split)
        for k in ("scene_id", "start_frame", "agent_id", "agent_type", "scored", "center"):
            assert a[k] == b[k], (split, k)
        for k in ("x", "y", "valid"):
            assert np.array_equal(a[k], b[k], equal_nan=True), (split, k)


def test_two_periods_in_one_file_and_several_files(tmp_path):
    # period 2 restarts its frame ids and reuses vehicle ids, 15 minutes later
    p1 = synthetic_rows()
    p2 = synthetic_rows(t0=1113433135300 + 15 * 60_000 - 7 * 100, first=5)
    write_raw(tmp_path / "both.txt", sorted(p1 + p2, key=lambda r: int(r[0])))
    write_raw(tmp_path / "other.txt", synthetic_rows(vehicles=range(5, 30)))
    m = ngsim.prepare([tmp_path / "both.txt", tmp_path / "other.txt"], tmp_path / "out",
                      progress=False)
    assert sorted(m["periods"]) == ["both.p1", "both.p2", "other"]
    for name, rows in (("both.p1", p1), ("both.p2", p2)):
        frames = [int(r[1]) for r in rows]
        assert m["periods"][name]["frames"] == [min(frames), max(frames)]
        assert m["periods"][name]["phase"] == min(frames) % 2
        assert m["periods"][name]["rows"] == len(rows)
    assert [s["name"] for s in m["sources"]] == ["both.txt", "other.txt"]
    c = load(tmp_path / "out" / "ngsim", "train")
    assert set(c["source"]) == {"both.p1", "both.p2", "other"}
    # without Global_Time the periods cannot be told apart: the reused ids then collide
    both = sorted(p1 + p2, key=lambda r: int(r[0]))
    header = [h for h in CSV_HEADER if h != "global_time"]
    path = write_csv(tmp_path / "no_time.csv", [r[:3] + r[4:] for r in both], header)
    with pytest.raises(PrepareError, match=r"no_time.csv:\d+: frame \d+ of vehicle 1 goes "
                       "backwards"):
        ngsim.prepare(path, tmp_path / "out2", progress=False)


def test_running_twice_is_a_no_op(synth, tmp_path, capsys):
    from grip_lightning.cli.main import main

    out = tmp_path / "out"
    m1 = ngsim.prepare(synth, out, progress=False)
    before = {p: p.stat().st_mtime_ns for p in (out / "ngsim").iterdir()}
    m2 = ngsim.prepare(synth, out, progress=False)
    assert m2["skipped"] is True and m2["fingerprint"] == m1["fingerprint"]
    assert {p: p.stat().st_mtime_ns for p in (out / "ngsim").iterdir()} == before
    assert main(["prepare", "ngsim", "--raw", str(synth), "--out", str(out), "--quiet"]) == 0
    assert "up to date" in capsys.readouterr().out
    m3 = ngsim.prepare(synth, out, ngsim.Options(stride_s=2.0), progress=False)
    assert m3["skipped"] is False and m3["stride_steps"] == 10
    assert sorted(os.listdir(out)) == ["ngsim"]


# ------------------------------------------------------------------ bad input
def _edit(rows: list[list[str]], line: int, field: int, value: str) -> list[list[str]]:
    rows = [list(r) for r in rows]
    rows[line - 1][field] = value
    return rows


def case_non_numeric(d: Path):
    return write_raw(d / "bad.txt", _edit(synthetic_rows(), 5, 4, "abc")), 5


def case_field_count(d: Path):
    rows = synthetic_rows()
    rows[6] = rows[6][:-1]
    return write_raw(d / "bad.txt", rows), 7


def case_backwards(d: Path):
    rows = synthetic_rows()
    rows[9], rows[10] = rows[10], rows[9]  # vehicle 1: frame f+1 then f
    return write_raw(d / "bad.txt", rows), 11


def case_reused_id(d: Path):
    rows = synthetic_rows()
    again = [list(r) for r in rows if r[0] == "3"][40:60]  # vehicle 3 again, overlapping
    for r in again:
        r[4] = "50.000"
    return write_raw(d / "bad.txt", rows + again), len(rows) + 1


def case_v_class(d: Path):
    return write_raw(d / "bad.txt", _edit(synthetic_rows(), 3, 10, "7")), 3


def case_missing_column(d: Path):
    header = [h for h in CSV_HEADER if h != "LOCAL_Y"]
    rows = [r[:5] + r[6:] for r in synthetic_rows()]
    return write_csv(d / "bad.csv", rows, header), 1


def case_nan(d: Path):
    return write_csv(d / "bad.csv", _edit(synthetic_rows(), 8, 4, "nan")), 9


def case_empty_value(d: Path):
    return write_csv(d / "bad.csv", _edit(synthetic_rows(), 12, 5, "")), 13


def case_empty_file(d: Path):
    (d / "bad.txt").write_text("")
    return d / "bad.txt", None


def _widest_line(rows: list[list[str]], offset: int = 1) -> int:
    xs = [float(r[4]) for r in rows]
    return xs.index(max(xs)) + offset


def case_feet_declared_metres(d: Path):
    rows = synthetic_rows()
    return write_raw(d / "bad.txt", rows), _widest_line(rows)


def case_metres_declared_feet(d: Path):
    rows = synthetic_rows(unit=0.3048)
    return write_raw(d / "bad.txt", rows), _widest_line(rows)


def case_header_says_metres(d: Path):
    rows = synthetic_rows()
    header = ["Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "local_x(m)",
              "local_y(m)", *CSV_HEADER[6:]]
    return write_csv(d / "bad.csv", rows, header), _widest_line(rows, offset=2)


def case_width_in_metres(d: Path):
    rows = [r[:9] + ["1.80"] + r[10:] for r in synthetic_rows()]
    return write_raw(d / "bad.txt", rows), 1


def case_length_suffix_wrong(d: Path):
    rows = [r[:8] + [f"{15 * 0.3048:.2f}"] + r[9:] for r in synthetic_rows()]
    header = ["Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "local_x(ft)",
              "local_y(ft)", "Global_X", "Global_Y", "v_Length(ft)", *CSV_HEADER[9:]]
    return write_csv(d / "bad.csv", rows, header), 2


POSITIONS_ONLY = ["Vehicle_ID", "Frame_ID", "Global_Time", "local_x", "local_y"]


def positions_only(rows: list[list[str]]) -> list[list[str]]:
    """The columns of the shared subset's export (no Lane_ID, v_Length, v_Width)."""
    return [[r[0], r[1], r[3], r[4], r[5]] for r in rows]


def case_metre_csv_without_unit(d: Path):
    rows = positions_only(synthetic_rows(unit=0.3048))
    return write_csv(d / "bad.csv", rows, POSITIONS_ONLY), 1


def one_lane_rows() -> list[list[str]]:
    """Five vehicles in one lane: nothing to tell feet from metres."""
    return positions_only([r for r in synthetic_rows(vehicles=range(6, 31, 6))])


def case_one_lane_csv(d: Path):
    return write_csv(d / "bad.csv", one_lane_rows(), POSITIONS_ONLY), 1


#: Bytes of a binary file, no newline among them (so the whole run is one line).
GARBAGE = random.Random(0).randbytes(3000).replace(b"\n", b"")


def case_binary_garbage(d: Path):
    p = write_raw(d / "bad.txt", synthetic_rows()[:40])
    p.write_bytes(p.read_bytes() + GARBAGE + b"\n")
    return p, 41


def case_latin1_csv(d: Path):
    p = write_csv(d / "bad.csv", synthetic_rows()[:30])
    lines = p.read_bytes().split(b"\n")
    lines[19] = b"12\xe9" + lines[19][2:]  # "café"-style Latin-1 byte in line 20
    p.write_bytes(b"\n".join(lines))
    return p, 20


def case_huge_id(d: Path):
    return write_csv(d / "bad.csv", _edit(synthetic_rows(), 25, 0, "1e30")), 26


def case_unclosed_quote(d: Path):
    return write_csv(d / "bad.csv", _edit(synthetic_rows(), 17, 5, '"12.5')), 18


def case_bad_gzip(d: Path):
    (d / "bad.csv.gz").write_bytes(b"\x1f\x8b" + GARBAGE[:500])
    return d / "bad.csv.gz", None


BAD = {
    "non-numeric": (case_non_numeric, [],
                    "column Local_X is not a number: 'abc' (expected a finite number)"),
    "field count": (case_field_count, [], "expected 18 whitespace-separated fields (Vehicle_ID "
                    "Frame_ID Total_Frames"),
    "frames backwards": (case_backwards, [], "frame 57 of vehicle 1 goes backwards (its "
                         "previous row, line 10, has frame 58)"),
    "reused vehicle id": (case_reused_id, [], "vehicle 3 has a second row for frame"),
    "v_Class": (case_v_class, [], "v_Class 7 is not a vehicle class (expected 1 motorcycle"),
    "missing column": (case_missing_column, [], "missing required column Local_Y (the header"),
    "nan": (case_nan, [], "column local_x is NaN or infinite: 'nan'"),
    "empty value": (case_empty_value, [], "column LOCAL_Y is empty (expected a number)"),
    "empty file": (case_empty_file, [], "file is empty"),
    "feet declared metres": (case_feet_declared_metres, ["--units", "m"],
                             "m if feet (expected 1.5..6.0 m): the positions look like feet, "
                             "not metres (units: --units m; pass --units ft)"),
    "metres declared feet": (case_metres_declared_feet, [],
                             "the positions look like metres, not feet (units: ft, as the raw "
                             "NGSIM text format defines; pass --units m)"),
    "metres declared feet (--units)": (case_metres_declared_feet, ["--units", "ft"],
                                       "the positions look like metres, not feet (units: "
                                       "--units ft; pass --units m)"),
    "header says metres": (case_header_says_metres, [],
                           "the positions look like feet, not metres (units: m from the header "
                           "(local_x(m)))"),
    "width in metres": (case_width_in_metres, [],
                        "median v_Width is 1.80 m wide if metres, 0.55 m if feet (expected "
                        "1.2..3.0 m): this looks like metres but other checks rule metres out"),
    "v_Length(ft) in metres": (case_length_suffix_wrong, [],
                               "median v_Length(ft) is 1.39 m (expected 2.0..12.0 m): is it in "
                               "metres? (the header says ft)"),
    "metre csv without a unit": (case_metre_csv_without_unit, [],
                                 "the header gives no unit for local_x/local_y and the data look "
                                 "like metres, not NGSIM's feet"),
    "nothing tells the unit": (case_one_lane_csv, [],
                               "nothing in the data tells feet from metres"),
    "binary garbage": (case_binary_garbage, [], "is not UTF-8 text (expected text: rows of "
                       "Vehicle_ID Frame_ID"),
    "latin-1 in a csv": (case_latin1_csv, [], "byte 0xe9 at column 3 is not UTF-8 text"),
    "vehicle id 1e30": (case_huge_id, [], "column VEHICLE_ID is out of range: '1e30' (expected "
                        "an integer within"),
    "unclosed quote": (case_unclosed_quote, [], "unclosed double quote"),
    "bad gzip": (case_bad_gzip, [], "not a readable gzip file"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_fails_with_file_line_and_leaves_output_alone(
    case, synth_good_out, tmp_path, capsys
):
    from grip_lightning.cli.main import main

    make, extra, expected = BAD[case]
    d = tmp_path / "raw"
    d.mkdir()
    path, line = make(d)
    out = tmp_path / "out"
    out.mkdir()
    (out / "ngsim").mkdir()
    for name, data in snapshot(synth_good_out / "ngsim").items():
        (out / "ngsim" / name).write_bytes(data)
    before = snapshot(out)
    argv = ["prepare", "ngsim", "--raw", str(path), "--out", str(out), "--quiet", *extra]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    where = f"{path}:{line}: " if line is not None else f"{path}: "
    assert err[0].startswith(f"grip: error: {where}"), err[0]
    assert expected in err[0], err[0]
    if case == "reused vehicle id":
        assert "(a Vehicle_ID reused for two overlapping tracks?)" in err[0]
    assert snapshot(out) == before, "a failed prepare changed the earlier output"
    assert os.listdir(out) == ["ngsim"], "temp folders left in --out"


# ------------------------------------------------------------------ units without a suffix
def test_lane_spacing_finds_the_lane_grid():
    rng = np.random.default_rng(0)
    lane = rng.integers(0, 5, 20_000)
    x = 1.8 + 3.6 * lane + rng.normal(0, 0.35, lane.size)  # 3.6 m lanes, metres
    r, period, lanes = ngsim.lane_spacing(x, 2.7, 4.6)
    assert r > 0.6 and abs(period - 3.6) < 0.05 and lanes == 5
    r_ft, _, _ = ngsim.lane_spacing(x, 2.7 / 0.3048, 4.6 / 0.3048)  # the feet reading
    assert r_ft < 0.5 * r
    r_ft, period_ft, _ = ngsim.lane_spacing(x / 0.3048, 2.7 / 0.3048, 4.6 / 0.3048)
    assert abs(r_ft - r) < 1e-6 and abs(period_ft * 0.3048 - 3.6) < 0.05
    one = ngsim.lane_spacing(1.8 + rng.normal(0, 0.35, 5000), 2.7, 4.6)
    assert one[2] == 1  # one lane: no spacing to measure


def test_csv_without_a_unit_suffix_is_feet_only_when_the_lanes_show_it(synth_good_out,
                                                                       tmp_path):
    # feet, positions only (no Lane_ID / v_Length / v_Width): the lane spacing shows feet
    feet = write_csv(tmp_path / "feet.csv", positions_only(synthetic_rows()), POSITIONS_ONLY)
    m = ngsim.prepare(feet, tmp_path / "ft", progress=False)
    assert m["periods"]["feet"]["units"] == "ft" and m["periods"]["feet"]["units_from"] == "checks"
    # the same motion in metres needs --units m, then gives the same scenes
    metres = write_csv(tmp_path / "metres.csv", positions_only(synthetic_rows(unit=0.3048)),
                       POSITIONS_ONLY)
    with pytest.raises(PrepareError, match=r"metres.csv:1: the header gives no unit .* look like "
                       r"metres.*pass --units m"):
        ngsim.prepare(metres, tmp_path / "m", progress=False)
    with pytest.raises(PrepareError, match=r"look like metres, not feet \(units: --units ft; "
                       r"pass --units m\)"):
        ngsim.prepare(metres, tmp_path / "m", ngsim.Options(units="ft"), progress=False)
    assert not (tmp_path / "m").exists()
    m = ngsim.prepare(metres, tmp_path / "m", ngsim.Options(units="m"), progress=False)
    assert m["periods"]["metres"]["units_from"] == "--units"
    for split in SPLITS:
        a, b = load(tmp_path / "ft" / "ngsim", split), load(tmp_path / "m" / "ngsim", split)
        assert a["agent_id"] == b["agent_id"] and a["start_frame"] == b["start_frame"], split
        assert np.allclose(a["y"], b["y"], atol=1e-3, equal_nan=True), split


def test_nothing_to_check_needs_units_but_raw_text_is_feet(tmp_path):
    path, _ = case_one_lane_csv(tmp_path)
    with pytest.raises(PrepareError, match="bad.csv:1: .*nothing in the data tells feet from "
                       "metres.*pass --units ft or --units m"):
        ngsim.prepare(path, tmp_path / "out", progress=False)
    m = ngsim.prepare(path, tmp_path / "out", ngsim.Options(units="ft"), progress=False)
    assert m["periods"]["bad"]["units"] == "ft"
    raw = write_raw(tmp_path / "raw.txt", synthetic_rows(vehicles=range(6, 31, 6)))
    m = ngsim.prepare(raw, tmp_path / "out", progress=False)
    assert (m["periods"]["raw"]["units"], m["periods"]["raw"]["units_from"]) == ("ft", "format")


def test_subset_without_its_unit_suffix_is_refused_until_units_m(subset, prepared, tmp_path):
    """The observed defect: metres without ``(m)`` went through as feet (640 train scenes)."""
    with gzip.open(subset, "rt") as f:
        header, rest = f.readline(), f.read()
    p = tmp_path / "us101_subset.csv"
    p.write_text(header.replace("(m)", "") + rest)
    with pytest.raises(PrepareError, match=r"us101_subset.csv:1: the header gives no unit for "
                       r"local_x/local_y and the data look like metres.* 3\.5\d m lanes if "
                       r"metres, 1\.0\d m if feet"):
        ngsim.prepare(p, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()
    m = ngsim.prepare(p, tmp_path / "out", ngsim.Options(units="m"), progress=False)
    assert m["splits"] == manifest_of(prepared)["splits"]
    assert m["splits"]["train"]["scenes"] == 1132


def test_bad_options(synth, tmp_path):
    with pytest.raises(PrepareError, match="--stride_s must be a positive multiple of 0.2"):
        ngsim.prepare(synth, tmp_path, ngsim.Options(stride_s=0.3), progress=False)
    with pytest.raises(PrepareError, match="file not found"):
        ngsim.prepare(tmp_path / "nope.txt", tmp_path, progress=False)
    assert not (tmp_path / "ngsim").exists()


# ------------------------------------------------------------------ CLI (real subprocess)
def test_cli_prepares_the_subset_and_prints_the_summary(subset, prepared, tmp_path):
    r = subprocess.run(
        [*grip_command(), "prepare", "ngsim", "--raw", str(subset), "--out", str(tmp_path),
         "--quiet"], capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith(f"{tmp_path / 'ngsim'}: written in "), lines[0]
    m = manifest_of(prepared)
    for split, line in zip(SPLITS, lines[1:], strict=True):
        c = m["splits"][split]
        assert line.split()[:5] == [split, str(c["scenes"]), "scenes", str(c["agents"]),
                                    "agents"]
    assert snapshot(tmp_path / "ngsim") == snapshot(prepared), "output not reproducible"


def test_cli_bad_file_exits_2_with_one_line(tmp_path):
    path, line = case_backwards(tmp_path)
    r = subprocess.run(
        [*grip_command(), "prepare", "ngsim", "--raw", str(path), "--out",
         str(tmp_path / "out"), "--quiet"], capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 2
    assert r.stdout == ""
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"grip: error: {path}:{line}: "), r.stderr
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------ lane and maneuver labels
LAT = {"keep": 0, "left": 1, "right": 2}
LON = {"normal": 0, "braking": 1}


def reference_maneuvers(lane: np.ndarray, y: np.ndarray, valid: np.ndarray,
                        history: int = LAST_OBS + 1) -> tuple[int, int]:
    """Deo & Trivedi's rule for one agent of one window, step by step in plain Python
    (5 Hz: 4 s = 20 steps, 3 s = 15, 5 s = 25)."""
    seen = [t for t in range(history) if valid[t]]
    if not seen:
        return -1, -1
    t0 = seen[-1]
    steps = range(len(valid))
    later = [t for t in steps if valid[t] and lane[t] >= 1 and t0 < t <= t0 + 20]
    earlier = [t for t in steps if valid[t] and lane[t] >= 1 and t0 - 20 <= t < t0]
    lat = -1
    if lane[t0] >= 1 and (later or earlier):
        up = later and lane[later[-1]] > lane[t0] or earlier and lane[earlier[0]] < lane[t0]
        down = later and lane[later[-1]] < lane[t0] or earlier and lane[earlier[0]] > lane[t0]
        lat = 2 if up else 1 if down else 0
    fut = [t for t in steps if valid[t] and t0 < t <= t0 + 25]
    hist = [t for t in steps if valid[t] and t0 - 15 <= t < t0]
    lon = -1
    if fut and hist:
        v_hist = (float(y[t0]) - float(y[hist[0]])) / (t0 - hist[0])
        v_fut = (float(y[fut[-1]]) - float(y[t0])) / (fut[-1] - t0)
        if v_hist > 0:
            lon = 1 if v_fut < 0.8 * v_hist else 0
    return lat, lon


def label_columns(folder: Path, split: str) -> dict:
    import pyarrow.parquet as pq

    t = pq.read_table(folder / f"{split}.parquet")
    names = t.column_names
    if "lane" not in names:
        return {"lane": None, "lat": None, "lon": None}
    col = t.column("lane").combine_chunks()
    return {
        "lane": col.flatten().to_numpy().reshape(t.num_rows, col.type.list_size),
        "lane_type": col.type.value_type,
        "lat": t.column("lat_maneuver").to_pylist(),
        "lon": t.column("lon_maneuver").to_pylist(),
        "lat_type": t.schema.field("lat_maneuver").type,
    }


FOUR_CARS = {1: "steady", 2: "left", 3: "right", 4: "braking"}


def four_car_rows(lane_id_lag: int = 6) -> list[list[str]]:
    """Four cars far apart along the road, 10 Hz frames 1..400, feet, 12 ft lanes (Lane_ID 3
    at x = 30 ft). The first window (frames 1..79) has its last observed step at frame 29;
    the maneuvers start there: car 2 moves a lane left and car 3 a lane right (x linear over
    frames 34..54, crossing the 12 ft boundary at frame 44; Lane_ID switches
    ``lane_id_lag`` frames later, so Lane_ID and Local_X disagree in between), car 4 brakes
    from 50 to 15 ft/s over frames 29..59; car 1 keeps 50 ft/s in its lane."""
    rows = []
    t_ref = 1113433135300
    for v, kind in FOUR_CARS.items():
        y = 1000.0 * v
        for f in range(1, 401):
            s = min(max((f - 34) / 20, 0.0), 1.0)  # lateral progress 0..1
            x = 30 + {"left": -12 * s, "right": 12 * s}.get(kind, 0.0)
            lane = 3 + {"left": -1, "right": 1}.get(kind, 0) * (f >= 44 + lane_id_lag)
            speed = 50.0
            if kind == "braking":
                speed = 50 - 35 * min(max((f - 29) / 30, 0.0), 1.0)
            if f > 1:
                y += speed / 10
            rows.append([
                str(v), str(f), "400", str(t_ref + 100 * f), f"{x:.3f}", f"{y:.3f}",
                "6451203.729", "1873252.549", "15.0", "6.40", "2", f"{speed:.2f}", "0.00",
                str(lane), "0", "0", "0.00", "0.00",
            ])
    return rows


def first_window_labels(folder: Path) -> dict[int, tuple[int, int, np.ndarray]]:
    """vehicle -> (lat, lon, lane (T,)) of its scene at the first window start."""
    c, lab = load(folder, "train"), label_columns(folder, "train")
    first = min(c["start_frame"])
    out = {}
    for i, (sf, v, centre) in enumerate(zip(c["start_frame"], c["agent_id"], c["center"],
                                            strict=True)):
        if sf == first and centre:
            out[v] = (lab["lat"][i], lab["lon"][i], lab["lane"][i])
    assert first == 1 and sorted(out) == sorted(FOUR_CARS), (first, sorted(out))
    return out


def test_four_cars_get_their_maneuvers_and_lanes_from_lane_id(tmp_path):
    lag = 6
    rows = four_car_rows(lag)
    path = write_raw(tmp_path / "four.txt", rows)
    m = ngsim.prepare(path, tmp_path / "out", progress=False)
    assert m["labels"] == ["lane", "lat_maneuver", "lon_maneuver"]
    assert m["periods"]["four"]["lanes"]["from"] == "Lane_ID"
    got = first_window_labels(tmp_path / "out" / "ngsim")
    want = {1: ("keep", "normal"), 2: ("left", "normal"), 3: ("right", "normal"),
            4: ("keep", "braking")}
    for v, (lat, lon) in want.items():
        assert got[v][:2] == (LAT[lat], LON[lon]), (FOUR_CARS[v], got[v][:2])
    # the lane column is Lane_ID at every step (frame 1 + 2 t), not Local_X's lane
    lane_id = {(int(r[0]), int(r[1])): int(r[13]) for r in rows}
    for v in FOUR_CARS:
        assert got[v][2].tolist() == [lane_id[(v, 1 + 2 * t)] for t in range(STEPS)]
    # Lane_ID lags Local_X: frame 45 (step 22) is still lane 3 by Lane_ID, 2 by x
    assert got[2][2][22] == 3 and got[3][2][22] == 3 and got[2][2][25] == 2
    lab = label_columns(tmp_path / "out" / "ngsim", "train")
    assert str(lab["lane_type"]) == "int8" and str(lab["lat_type"]) == "int8"
    counts = m["splits"]["train"]
    assert sum(counts["lat_maneuver"].values()) == counts["agents"]
    assert set(counts["lat_maneuver"]) == {"keep", "left", "right", "unknown"}
    assert set(counts["lon_maneuver"]) == {"normal", "braking", "unknown"}


def test_without_lane_id_lanes_come_from_local_x_in_12_ft_lanes(tmp_path):
    rows = four_car_rows()
    path = write_csv(tmp_path / "four.csv", positions_only(rows), POSITIONS_ONLY)
    m = ngsim.prepare(path, tmp_path / "out", ngsim.Options(units="ft"), progress=False)
    rule = m["periods"]["four"]["lanes"]
    assert rule["from"] == "Local_X" and rule["rule"] == "12 ft", rule
    assert rule["width_m"] == round(12 * 0.3048, 4) and rule["first_boundary_m"] == 0.0
    got = first_window_labels(tmp_path / "out" / "ngsim")
    x = {(int(r[0]), int(r[1])): float(r[4]) for r in rows}
    for v in FOUR_CARS:  # floor(x / 12 ft) + 1
        assert got[v][2].tolist() == [math.floor(x[(v, 1 + 2 * t)] / 12) + 1
                                      for t in range(STEPS)], v
    assert [got[v][:2] for v in sorted(FOUR_CARS)] == [(0, 0), (1, 0), (2, 0), (0, 1)]


def test_lane_rule_uses_12_ft_or_the_measured_grid():
    rng = np.random.default_rng(1)
    lane = rng.integers(0, 5, 20_000)
    ft12 = 12 * 0.3048
    # centres at 12 ft lane centres: exactly the 12 ft rule
    r = ngsim.lane_rule(ft12 * (lane + 0.5) + rng.normal(0, 0.3, lane.size))
    assert (r["rule"], r["width_m"], r["first_boundary_m"]) == ("12 ft", ft12, 0.0), r
    # 3.5 m lanes whose centres start at 2.2 m (the shared subset's look): the measured grid,
    # boundaries half way between the measured centres
    x = 2.2 + 3.5 * lane + rng.normal(0, 0.3, lane.size)
    r = ngsim.lane_rule(x)
    assert r["rule"] == "measured grid" and abs(r["width_m"] - 3.5) < 0.05, r
    assert abs(r["first_boundary_m"] - 0.45) < 0.1, r
    got = np.maximum(np.floor((x - r["first_boundary_m"]) / r["width_m"]) + 1, 1)
    assert (got == lane + 1).mean() > 0.99
    # 12 ft lanes shifted by a third of a lane: measured too
    r = ngsim.lane_rule(ft12 * (lane + 0.5) + ft12 / 3 + rng.normal(0, 0.3, lane.size))
    assert r["rule"] == "measured grid" and abs(r["first_boundary_m"] - ft12 / 3) < 0.1, r
    # no grid (uniform positions): the 12 ft rule, said so
    r = ngsim.lane_rule(rng.uniform(0, 18, 20_000))
    assert r["rule"].startswith("12 ft (no lane grid") and r["width_m"] == ft12


def test_an_older_prepared_folder_is_rebuilt_with_labels(tmp_path, monkeypatch):
    from grip_lightning.prep import output

    path = write_raw(tmp_path / "four.txt", four_car_rows())
    monkeypatch.setattr(output, "SCHEMA_VERSION", 1)  # as the code before the labels
    old = ngsim.prepare(path, tmp_path / "out", progress=False)
    monkeypatch.undo()
    new = ngsim.prepare(path, tmp_path / "out", progress=False)
    assert new["skipped"] is False and new["fingerprint"] != old["fingerprint"]
    assert new["schema_version"] == SCHEMA_VERSION


def test_real_subset_has_labels_matching_the_rule(prepared, tables):
    """The shared subset (no Lane_ID): lanes from the measured Local_X grid, maneuvers as a
    plain-Python reading of the rule gives them; prints the class counts (docs/datasets.md)."""
    m = manifest_of(prepared)
    assert m["labels"] == ["lane", "lat_maneuver", "lon_maneuver"]
    for src, p in m["periods"].items():
        assert p["lanes"]["from"] == "Local_X" and p["lanes"]["rule"] == "measured grid", src
        assert 3.4 < p["lanes"]["width_m"] < 3.6, src
    lines = []
    for split in SPLITS:
        c, lab = tables[split], label_columns(prepared, split)
        lane = lab["lane"]
        assert ((lane == -1) == ~c["valid"]).all(), split  # every observed step has a lane
        assert set(np.unique(lane[c["valid"]])) <= set(range(1, 7)), split
        for i in range(len(c["agent_id"])):
            want = reference_maneuvers(lane[i], c["y"][i], c["valid"][i])
            assert (lab["lat"][i], lab["lon"][i]) == want, (split, i)
        counts = m["splits"][split]
        lat, lon = np.array(lab["lat"]), np.array(lab["lon"])
        assert counts["lat_maneuver"] == {k: int((lat == v).sum()) for k, v in
                                          {**LAT, "unknown": -1}.items()}
        assert counts["lon_maneuver"] == {k: int((lon == v).sum()) for k, v in
                                          {**LON, "unknown": -1}.items()}
        centre = np.array(c["center"])
        lines.append(f"{split}: {counts['agents']} vehicles, lat {counts['lat_maneuver']}, "
                     f"lon {counts['lon_maneuver']}; centres: lat "
                     f"{np.bincount(lat[centre] + 1, minlength=4).tolist()} (unknown, keep, "
                     f"left, right), lon {np.bincount(lon[centre] + 1, minlength=3).tolist()} "
                     "(unknown, normal, braking)")
    # every class occurs in the training split of this lane-change subset
    assert all(v > 0 for k, v in m["splits"]["train"]["lat_maneuver"].items() if k != "unknown")
    assert m["splits"]["train"]["lon_maneuver"]["braking"] > 0
    print("\n" + "\n".join(lines))
