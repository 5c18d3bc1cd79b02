"""`grip prepare table` on the real ETH/UCY files and the US-101 subset, and bad tables.

The reference side reads the files with ``str.split`` / ``csv`` and dicts only (no polars, no
grip_lightning.prep code), so a shared bug cannot make both sides agree.
"""

from __future__ import annotations

import csv
import gzip
import json
import os
import random
import shutil
import subprocess
import sys
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from contract_rows import load_contract_rows

from grip_lightning.prep import table
from grip_lightning.prep.errors import PrepareError

SHARED_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
ETH_UCY = SHARED_DATA / "eth_ucy"
SUBSET = SHARED_DATA / "ngsim_us101_subset" / "us101_subset.csv.gz"
SPLITS = ("train", "val", "test")
H, F = 8, 12
STEPS = H + F
ETH = table.Options(
    name="eth_ucy", frame="0", agent="1", x="2", y="3", units="m", dt=0.4, history=H,
    future=F, split="leave-one-out", test_source="biwi_eth",
)


# ------------------------------------------------------------------ independent reference
def read_text(path: Path) -> dict[int, dict[int, tuple[float, float]]]:
    """frame -> agent -> (x, y)."""
    frames: dict[int, dict[int, tuple[float, float]]] = defaultdict(dict)
    for line in path.read_text().splitlines():
        p = line.split()
        if p:
            frames[int(float(p[0]))][int(float(p[1]))] = (float(p[2]), float(p[3]))
    return dict(frames)


def reference_windows(frames: dict, lo: int, hi: int, step: int = 10, stride: int = 1):
    """start frame -> (agents, scored) for windows inside frames lo..hi (first grid frame on)."""
    first = min(frames)
    s = lo + (first - lo) % step
    out = {}
    while s + step * (STEPS - 1) <= hi:
        if frames.get(s + step * (H - 1)):
            agents: set[int] = set()
            for t in range(STEPS):
                agents.update(frames.get(s + step * t, {}))
            out[s] = (agents, set(frames[s + step * (H - 1)]))
        s += step * stride
    return out


load = load_contract_rows


def scenes_of(c: dict) -> dict[tuple[str, int], tuple[set, set]]:
    out: dict[tuple[str, int], tuple[set, set]] = defaultdict(lambda: (set(), set()))
    for src, sf, a, sc in zip(c["source"], c["start_frame"], c["agent_id"], c["scored"],
                              strict=True):
        out[(src, sf)][0].add(a)
        if sc:
            out[(src, sf)][1].add(a)
    return dict(out)


def check_positions(c: dict, raw: dict[str, dict], step: int) -> None:
    """Every valid step is the raw row at start + step * t; invalid steps have none."""
    n, steps = c["valid"].shape
    ex = np.full((n, steps, 2), np.nan)
    ev = np.zeros((n, steps), dtype=bool)
    for i, (src, sf, a) in enumerate(zip(c["source"], c["start_frame"], c["agent_id"],
                                         strict=True)):
        for t in range(steps):
            r = raw[src].get(sf + step * t, {}).get(a)
            if r is not None:
                ex[i, t], ev[i, t] = r, True
    assert (c["valid"] == ev).all()
    for k, name in enumerate(("x", "y")):
        assert np.isnan(c[name][~ev]).all()
        assert (c[name][ev] == ex[..., k][ev]).all(), name  # float64: exact


def manifest_of(folder: Path) -> dict:
    return json.loads((folder / "manifest.json").read_text())


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


# ------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def eth_files() -> list[Path]:
    files = sorted(ETH_UCY.glob("*.txt"))
    if len(files) != 8:
        if os.environ.get("CI"):
            pytest.fail(f"CI: real ETH/UCY data missing at {ETH_UCY}")
        pytest.skip(f"real ETH/UCY files not found at {ETH_UCY} (expected ../shared/data)")
    return files


@pytest.fixture(scope="module")
def eth_raw(eth_files) -> dict[str, dict]:
    return {p.stem: read_text(p) for p in eth_files}


@pytest.fixture(scope="module")
def eth_prepared(eth_files, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("eth")
    table.prepare(eth_files, out, ETH, progress=False)
    return out / "eth_ucy"


@pytest.fixture(scope="module")
def eth_tables(eth_prepared) -> dict[str, dict]:
    return {s: load(eth_prepared, s) for s in SPLITS}


# ------------------------------------------------------------------ ETH/UCY leave-one-out
def test_leave_one_out_tests_on_biwi_eth_whole(eth_prepared, eth_raw, eth_tables):
    m = manifest_of(eth_prepared)
    assert (m["history"], m["future"], m["dt_seconds"]) == (8, 12, 0.4)
    assert m["frame_step_inferred"] is True
    assert {s: r["frame_step"] for s, r in m["frame_ranges"].items()} == dict.fromkeys(
        eth_raw, 10)
    assert m["recordings"]["test"] == ["biwi_eth"]
    assert "biwi_eth" not in m["recordings"]["train"] + m["recordings"]["val"]
    eth = eth_raw["biwi_eth"]
    want = {("biwi_eth", s): v
            for s, v in reference_windows(eth, min(eth), max(eth)).items()}
    got = scenes_of(eth_tables["test"])
    assert set(got) == set(want)
    assert got == want
    assert m["splits"]["test"]["scenes"] == len(want)


def test_other_sources_keep_their_last_tenth_for_val(eth_prepared, eth_raw, eth_tables):
    m = manifest_of(eth_prepared)
    got = {s: scenes_of(eth_tables[s]) for s in ("train", "val")}
    for src, frames in eth_raw.items():
        if src == "biwi_eth":
            continue
        first, last = min(frames), max(frames)
        edge = first + round(0.9 * (last - first + 1))
        ranges = m["frame_ranges"][src]["splits"]
        assert ranges == {"train": [first, edge - 1], "val": [edge, last]}
        for split, (lo, hi) in ranges.items():
            want = {(src, s): v for s, v in reference_windows(frames, lo, hi).items()}
            mine = {k: v for k, v in got[split].items() if k[0] == src}
            assert mine == want, f"{src} {split}: windows differ"
            assert want, f"{src} {split}: no windows"


def test_eth_positions_match_the_raw_files(eth_raw, eth_tables):
    ids = []
    for split, c in eth_tables.items():
        check_positions(c, eth_raw, 10)
        assert set(c["agent_type"]) == {1}  # no --type: the default
        assert (np.asarray(c["scored"]) == c["valid"][:, H - 1]).all()
        ids += sorted(set(c["scene_id"]))
        keys = list(zip(c["scene_id"], [not s for s in c["scored"]], c["agent_id"],
                        strict=True))
        assert all(a < b for a, b in zip(keys, keys[1:], strict=False)), split
    assert len(ids) == len(set(ids))


def test_parquet_and_csv_inputs_read_like_the_text(eth_files, tmp_path):
    pick = [p for p in eth_files if p.stem in ("biwi_eth", "uni_examples")]
    (tmp_path / "pq").mkdir()
    (tmp_path / "csv").mkdir()
    for p in pick:
        rows = [line.split() for line in p.read_text().splitlines() if line.strip()]
        cols = list(zip(*rows, strict=True))
        pq.write_table(pa.table({
            "Frame": pa.array([int(float(v)) for v in cols[0]]),
            "Ped": pa.array([float(v) for v in cols[1]]),
            "X": pa.array([float(v) for v in cols[2]]),
            "Y": pa.array([float(v) for v in cols[3]]),
        }), tmp_path / "pq" / f"{p.stem}.parquet")
        with open(tmp_path / "csv" / f"{p.stem}.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["frame_id", "ped_id", "pos_x(m)", "pos_y(m)"])
            w.writerows(rows)
    opts = replace(ETH, name="two", test_source="uni_examples")
    a = table.prepare(pick, tmp_path / "a", opts, progress=False)
    b = table.prepare(sorted((tmp_path / "pq").iterdir()), tmp_path / "b",
                      replace(opts, frame="frame", agent="PED", x="x", y="Y"), progress=False)
    c = table.prepare(sorted((tmp_path / "csv").iterdir()), tmp_path / "c",
                      replace(opts, frame="Frame_ID", agent="ped_id", x="POS_X", y="pos_y(m)"),
                      progress=False)
    assert a["splits"] == b["splits"] == c["splits"]
    for split in SPLITS:
        ta = load(tmp_path / "a" / "two", split)
        for other in ("b", "c"):
            tb = load(tmp_path / other / "two", split)
            assert ta.keys() == tb.keys()
            for k, v in ta.items():
                assert np.array_equal(v, tb[k], equal_nan=k in ("x", "y", "heading")), \
                    (other, split, k)


def test_explicit_frame_step_downsamples(eth_files, eth_raw, tmp_path):
    p = next(f for f in eth_files if f.stem == "crowds_zara01")
    opts = replace(ETH, name="z", split="time", test_source=None, frame_step=20, dt=0.8,
                   history=4, future=6)
    m = table.prepare([p], tmp_path, opts, progress=False)
    frames = eth_raw["crowds_zara01"]
    first = min(frames)
    off = sum(len(v) for f, v in frames.items() if (f - first) % 20)
    assert m["frame_ranges"]["crowds_zara01"]["rows_off_grid"] == off > 0
    c = load(tmp_path / "z", "train")
    assert c["valid"].shape[1] == 10
    assert all((sf - first) % 20 == 0 for sf in c["start_frame"])
    for i, (sf, a) in enumerate(zip(c["start_frame"], c["agent_id"], strict=True)):
        for t in np.flatnonzero(c["valid"][i]):
            assert c["x"][i, t] == frames[sf + 20 * t][a][0]
    # time split: val and test are the later 10 % and 25 % of the frame range
    r = m["frame_ranges"]["crowds_zara01"]["splits"]
    n = max(frames) - first + 1
    assert r["val"][0] == first + round(0.65 * n) and r["test"][0] == first + round(0.75 * n)


# ------------------------------------------------------------------ the US-101 subset CSV
def test_us101_csv_through_the_generic_reader(tmp_path):
    if not SUBSET.is_file():
        if os.environ.get("CI"):
            pytest.fail(f"CI: real NGSIM subset missing at {SUBSET}")
        pytest.skip(f"real NGSIM subset not found at {SUBSET}")
    opts = table.Options(name="us101", frame="Frame_ID", agent="Vehicle_ID", x="local_x(m)",
                         y="local_y(m)", units="m", dt=0.1, history=10, future=10, stride=100)
    m = table.prepare(SUBSET, tmp_path, opts, progress=False)
    assert m["frame_ranges"]["us101_subset"]["frame_step"] == 1
    raw: dict[int, dict[int, tuple[float, float]]] = defaultdict(dict)
    with gzip.open(SUBSET, "rt", newline="") as f:
        for row in csv.DictReader(f):
            raw[int(row["Frame_ID"])][int(row["Vehicle_ID"])] = (
                float(row["local_x(m)"]), float(row["local_y(m)"]))
    c = load(tmp_path / "us101", "test")
    assert len(c["agent_id"]) > 100
    assert c["valid"].shape[1] == 20
    check_positions(c, {"us101_subset": raw}, 1)
    with pytest.raises(PrepareError, match=r"us101_subset.csv.gz:1: column local_x\(m\) says m "
                       r"but --units is ft"):
        table.prepare(SUBSET, tmp_path / "ft", replace(opts, units="ft"), progress=False)


# ------------------------------------------------------------------ bad tables
SMALL = "biwi_eth.txt"


def _text(d: Path, eth_files, edit=None) -> tuple[Path, int | None]:
    src = next(p for p in eth_files if p.name == SMALL)
    lines = src.read_text().splitlines(keepends=True)[:400]
    line = None
    if edit is not None:
        lines, line = edit(lines)
    p = d / SMALL
    p.write_bytes("".join(lines).encode("utf-8", "surrogateescape"))
    return p, line


def _field(line: int, index: int, value: str):
    def edit(lines):
        f = lines[line - 1].split("\t")
        f[index] = value
        lines[line - 1] = "\t".join(f).rstrip("\n") + "\n"
        return lines, line
    return edit


def _duplicate(lines):
    lines.insert(6, lines[3])  # line 4 (frame 800, agent 2) again as line 7
    return lines, 7


def _backwards(lines):
    # agent 1's rows are lines 1, 2, 3, 5, 7: line 5 (frame 810) -> frame 770 (< 800)
    f = lines[4].split("\t")
    assert f[0] == "810" and f[1] == "1.0"
    f[0] = "770"
    lines[4] = "\t".join(f)
    return lines, 5


def _off_grid(lines):
    f = lines[9].split("\t")
    f[0] = str(int(f[0]) + 3)
    lines[9] = "\t".join(f)
    return lines, 10


def _short_line(lines):
    lines[19] = "\t".join(lines[19].split("\t")[:3]) + "\n"
    return lines, 20


def _empty(lines):
    return [], None


def _garbage(lines):
    # str with surrogate escapes: _text writes them back as the raw (non-UTF-8) bytes
    lines[49] = random.Random(0).randbytes(2000).replace(b"\n", b"").decode(
        "utf-8", "surrogateescape") + "\n"
    return lines, 50


def _latin1(lines):
    lines[59] = lines[59].replace("\t", "\udce9\t", 1)  # byte 0xe9 after the frame id
    return lines, 60


def _separator_first_line(lines):
    lines[0] = lines[0].replace("\t", "\x1f", 1)  # polars' own separator, in line 1
    return lines, 1


TEXT_CASES = {
    "non-numeric": (_field(30, 2, "abc"), "column 2 is not a number: 'abc' (expected a finite"),
    "nan": (_field(31, 3, "nan"), "column 3 is NaN or infinite: 'nan'"),
    "non-integer agent": (_field(32, 1, "1.5"), "column 1 must be an integer, got '1.5'"),
    "duplicate": (_duplicate, "agent 2 has a second row for frame 800 (the first is line 4); "
                  "expected one row per agent and frame"),
    "backwards": (_backwards, "frame 770 of agent 1 goes backwards (its previous row, line 3, "
                  "has frame 800)"),
    "off grid": (_off_grid, "is off the time grid of this file (expected first frame 780 + "
                 "k * 10"),
    "short line": (_short_line, "expected at least 4 whitespace-separated fields, got 3"),
    "empty file": (_empty, "file is empty"),
    "binary garbage": (_garbage, "is not UTF-8 text (expected text: rows of frame(column 0)"),
    "latin-1 byte": (_latin1, "is not UTF-8 text"),
    "separator byte in line 1": (_separator_first_line, "expected at least 4 "
                                 "whitespace-separated fields, got 3"),
    "agent id 1e30": (_field(33, 1, "1e30"), "column 1 is out of range: '1e30' (expected an "
                      "integer within"),
}


@pytest.fixture(scope="module")
def good_out(eth_files, tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("good")
    p, _ = _text(d, eth_files)
    out = d / "out"
    table.prepare([p], out, replace(ETH, name="small", split="time", test_source=None),
                  progress=False)
    return out


ARGV = ["prepare", "table", "--name", "small", "--frame", "0", "--agent", "1", "--x", "2",
        "--y", "3", "--units", "m", "--dt", "0.4", "--history", "8", "--future", "12",
        "--quiet"]


@pytest.mark.parametrize("case", list(TEXT_CASES))
def test_bad_text_fails_with_file_line_and_leaves_output_alone(
    case, eth_files, good_out, tmp_path, capsys
):
    from grip_lightning.cli.main import main

    edit, expected = TEXT_CASES[case]
    path, line = _text(tmp_path, eth_files, edit)
    out = tmp_path / "out"
    shutil.copytree(good_out, out)
    before = snapshot(out)
    assert main([*ARGV, "--raw", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    where = f"{path}:{line}: " if line is not None else f"{path}: "
    assert err[0].startswith(f"grip: error: {where}"), err[0]
    assert expected in err[0], err[0]
    assert snapshot(out) == before
    assert os.listdir(out) == ["small"]


CSV_GOOD = "frame,agent,x,y\n0,1,1.0,2.0\n0,2,3.0,4.0\n1,1,1.5,2.0\n1,2,3.5,4.0\n"
CSV_CASES = {
    "missing column": ("frame,agent,x,Y_pos\n0,1,1.0,2.0\n", 1,
                       "missing required column y (the header has frame, agent, x, Y_pos)"),
    "extra field": (CSV_GOOD.replace("3.5", "3,5x"), 5, "expected 4 comma-separated "
                    "fields (as in the header), got 5"),
    "text value": (CSV_GOOD.replace("3.5", "3.5m"), 5, "column x is not a number: '3.5m'"),
    "nan": (CSV_GOOD.replace("1.5", "NaN"), 4, "column x is NaN or infinite: 'NaN'"),
    "empty value": (CSV_GOOD.replace("1,1.5,2.0", "1,,2.0"), 4, "column x is empty"),
    "duplicate": (CSV_GOOD + "0,2,9.0,9.0\n", 6, "agent 2 has a second row for frame 0 (the "
                  "first is line 3)"),
    "backwards": ("frame,agent,x,y\n0,1,1.0,2.0\n2,1,1.0,2.0\n1,1,1.0,2.0\n", 4,
                  "frame 1 of agent 1 goes backwards (its previous row, line 3, has frame 2)"),
    "header only": ("frame,agent,x,y\n", None, "file has no data rows"),
    "latin-1 byte": (CSV_GOOD.replace("3.5", "3\udce95"), 5, "byte 0xe9 at column 6 is not "
                     "UTF-8 text"),
    "binary garbage": (CSV_GOOD + random.Random(1).randbytes(2000).replace(b"\n", b"").decode(
        "utf-8", "surrogateescape"), 6, "is not UTF-8 text"),
    "unclosed quote": (CSV_GOOD.replace("1,1.5", '1,"1.5'), 4, "unclosed double quote"),
    "agent id 1e30": (CSV_GOOD.replace("1,2,3.5", "1,1e30,3.5"), 5,
                      "column agent is out of range: '1e30'"),
    "empty": ("", None, "file is empty"),
}


@pytest.mark.parametrize("case", list(CSV_CASES))
def test_bad_csv(case, tmp_path):
    text, line, expected = CSV_CASES[case]
    p = tmp_path / "walk.csv"
    p.write_bytes(text.encode("utf-8", "surrogateescape"))
    opts = table.Options(name="w", frame="frame", agent="agent", x="x", y="y", units="m",
                         dt=0.1, history=1, future=1)
    with pytest.raises(PrepareError) as e:
        table.prepare([p], tmp_path / "out", opts, progress=False)
    msg = str(e.value)
    prefix = f"{p}:{line}: " if line is not None else f"{p}: "
    assert msg.startswith(prefix) and expected in msg, msg
    assert not (tmp_path / "out").exists()


def test_good_csv_and_options(tmp_path):
    p = tmp_path / "walk.csv"
    p.write_text(CSV_GOOD)
    opts = table.Options(name="w", frame="frame", agent="agent", x="x", y="y", units="ft",
                         dt=0.1, history=1, future=1, val_frac=0.0, test_frac=0.0)
    m = table.prepare([p], tmp_path, opts, progress=False)
    assert m["splits"]["train"]["scenes"] == 1
    c = load(tmp_path / "w", "train")
    assert c["x"][:, 1].tolist() == [np.float32(1.5 * 0.3048), np.float32(3.5 * 0.3048)]
    assert table.prepare([p], tmp_path, opts, progress=False)["skipped"] is True
    for bad, msg in [
        ({"split": "leave-one-out"}, "needs --test_source"),
        ({"split": "leave-one-out", "test_source": "nope"},
         "--test_source .nope. is not one of the sources"),
        ({"x": "0"}, "missing required column 0"),
        ({"units": "yd"}, "--units must be m or ft"),
        ({"history": 0}, "--history must be >= 1"),
        ({"frame_step": 0}, "--frame_step must be >= 1"),
        ({"default_type": 200}, "--default_type must fit int8"),
        ({"name": "a/b"}, "--name must be a plain folder name"),
    ]:  # a bad value is refused building the options (their __post_init__), or by prepare
        with pytest.raises(PrepareError, match=msg):
            table.prepare([p], tmp_path / "x", replace(opts, **bad), progress=False)
    with pytest.raises(PrepareError, match="this file has no header"):
        table.prepare([p.rename(tmp_path / "walk.txt")], tmp_path / "x",
                      replace(opts, frame="frame"), progress=False)
    # a column is named by the flag that gave it (--agent, not its role agent_id)
    with pytest.raises(PrepareError, match=r"--agent 'agent': this file has no header .*"
                       r"\(expected e\.g\. --agent 0\)"):
        table.prepare([tmp_path / "walk.txt"], tmp_path / "x", replace(opts, frame="0"),
                      progress=False)
    with pytest.raises(PrepareError, match=r"--type 'kind': this file has no header"):
        table.prepare([tmp_path / "walk.txt"], tmp_path / "x",
                      replace(opts, frame="0", agent="1", x="2", y="3", type="kind"),
                      progress=False)


# ------------------------------------------------------------------ --resample_dt
def _positions_by_step(c: dict) -> dict[int, dict[int, tuple[float, float]]]:
    """agent -> new step -> (x, y), from every window's valid steps (start_frame = step)."""
    out: dict[int, dict[int, tuple[float, float]]] = defaultdict(dict)
    for i, (sf, a) in enumerate(zip(c["start_frame"], c["agent_id"], strict=True)):
        for t in np.flatnonzero(c["valid"][i]):
            out[int(a)][int(sf) + int(t)] = (float(c["x"][i, t]), float(c["y"][i, t]))
    return dict(out)


def test_resample_interpolates_tracks_onto_the_new_step_and_never_across_gaps(tmp_path):
    # dt 0.4 s -> 0.5 s. Agent 1 walks x = 2 t + 1, y = -t (t in s) over frames 0..10;
    # agent 2 is seen at frames 0-2 and 5-7 (a gap from 0.8 s to 2.0 s).
    lines = ["frame,agent,x,y"]
    for f in range(11):
        lines.append(f"{f},1,{2 * 0.4 * f + 1},{-0.4 * f}")
    for f in (0, 1, 2, 5, 6, 7):
        lines.append(f"{f},2,{10.0 + f},{5.0}")
    p = tmp_path / "walk.csv"
    p.write_text("\n".join(lines) + "\n")
    opts = table.Options(name="r", frame="frame", agent="agent", x="x", y="y", units="m",
                         dt=0.4, history=1, future=1, val_frac=0.0, test_frac=0.0,
                         resample_dt=0.5)
    m = table.prepare([p], tmp_path, opts, progress=False)
    assert m["dt_seconds"] == 0.5 and m["options"]["resample_dt"] == 0.5
    got = _positions_by_step(load(tmp_path / "r", "train"))
    # agent 1: 0.0 .. 4.0 s, every new step, exactly on the line
    assert sorted(got[1]) == list(range(9))
    for k, (x, y) in got[1].items():
        assert x == pytest.approx(2 * 0.5 * k + 1, abs=1e-5)
        assert y == pytest.approx(-0.5 * k, abs=1e-6)
    # agent 2: 0.0 and 0.5 s (inside 0-0.8 s), 2.0 s (= frame 5 exactly), 2.5 s (frames 6-7);
    # 1.0 and 1.5 s fall in the gap and are not made up
    assert sorted(got[2]) == [0, 1, 4, 5]
    assert got[2][1][0] == pytest.approx(10.0 + 1.25)  # 0.5 s = frame 1.25
    assert got[2][4][0] == pytest.approx(15.0)
    assert got[2][5][0] == pytest.approx(16.25)
    for bad in (0.0, -0.5, float("nan")):
        with pytest.raises(PrepareError, match="--resample_dt must be > 0 seconds"):
            table.prepare([p], tmp_path / "x", replace(opts, resample_dt=bad), progress=False)


def test_resampled_eth_ucy_matches_an_interpolation_of_the_raw_files(eth_files, eth_raw,
                                                                     tmp_path):
    p = next(f for f in eth_files if f.stem == "crowds_zara01")
    opts = replace(ETH, name="z", split="time", test_source=None, val_frac=0.0,
                   test_frac=0.0, history=6, future=6, resample_dt=0.5)
    table.prepare([p], tmp_path, opts, progress=False)
    got = _positions_by_step(load(tmp_path / "z", "train"))
    frames = eth_raw["crowds_zara01"]  # frame -> agent -> (x, y); frames step by 10 = 0.4 s
    checked = 0
    for a, steps in got.items():
        for k, (x, y) in steps.items():
            f = k * 12.5  # 0.5 s in frames of 0.04 s
            lo = int(f // 10 * 10)
            w = (f - lo) / 10
            ex = frames[lo][a] if w == 0 else tuple(
                frames[lo][a][i] * (1 - w) + frames[lo + 10][a][i] * w for i in range(2))
            assert (x, y) == pytest.approx(ex, abs=1e-4)
            checked += 1
    # and every new step that has both raw neighbours (or a raw row at it) is there
    expected = 0
    for a in {a for fr in frames.values() for a in fr}:
        seen = sorted(f for f, fr in frames.items() if a in fr)
        lo_k, hi_k = -(-seen[0] * 2 // 25), seen[-1] * 2 // 25
        for k in range(lo_k, hi_k + 1):
            f = k * 12.5
            lo = int(f // 10 * 10)
            at_lo, at_hi = a in frames.get(lo, {}), a in frames.get(lo + 10, {})
            if (f == lo and at_lo) or (at_lo and at_hi):
                expected += 1
    assert checked == expected > 1000


# ------------------------------------------------------------------ CLI
def test_cli_prepares_eth_ucy(eth_files, eth_prepared, tmp_path):
    script = Path(sys.executable).with_name("grip")
    cmd = [str(script)] if script.is_file() else [sys.executable, "-m", "grip_lightning.cli"]
    r = subprocess.run(
        [*cmd, "prepare", "table", "--raw", *map(str, eth_files), "--out", str(tmp_path),
         "--name", "eth_ucy", "--frame", "0", "--agent", "1", "--x", "2", "--y", "3",
         "--units", "m", "--dt", "0.4", "--history", "8", "--future", "12", "--split",
         "leave-one-out", "--test_source", "biwi_eth", "--quiet"],
        capture_output=True, text=True, timeout=120,
    )
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith(f"{tmp_path / 'eth_ucy'}: written in ")
    m = manifest_of(eth_prepared)
    for split, line in zip(SPLITS, lines[1:], strict=True):
        assert line.split()[:3] == [split, str(m["splits"][split]["scenes"]), "scenes"]
    assert snapshot(tmp_path / "eth_ucy") == snapshot(eth_prepared)


def test_cli_default_type_and_bad_file(eth_files, tmp_path, capsys):
    from grip_lightning.cli.main import main

    p, _ = _text(tmp_path, eth_files)
    argv = [*ARGV, "--raw", str(p), "--out", str(tmp_path / "out")]
    assert main([*argv, "--default_type", "3"]) == 0
    assert "written in" in capsys.readouterr().out
    assert set(load(tmp_path / "out" / "small", "train")["agent_type"]) == {3}
    (tmp_path / "bad").mkdir()
    p2, _ = _text(tmp_path / "bad", eth_files, _field(12, 2, "x"))
    assert main([*ARGV, "--raw", str(p2), "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"grip: error: {p2}:12: column 2 is not a number: 'x' (expected a finite number)"


def test_cli_resample_dt(eth_files, tmp_path, capsys):
    from grip_lightning.cli.main import main

    p, _ = _text(tmp_path, eth_files)
    argv = [*ARGV, "--raw", str(p), "--out", str(tmp_path / "out"), "--resample_dt", "0.5"]
    assert main(argv) == 0
    m = manifest_of(tmp_path / "out" / "small")
    assert m["dt_seconds"] == 0.5 and m["options"]["dt"] == 0.4
    capsys.readouterr()
    assert main([*argv[:-1], "0"]) == 2
    assert capsys.readouterr().err.strip() == \
        "grip: error: --resample_dt must be > 0 seconds, got 0.0"


def test_no_window_is_an_error_and_keeps_the_earlier_dataset(tmp_path):
    """Tracks too short for one window would write an empty dataset over a good one."""
    p = tmp_path / "walk.csv"
    p.write_text(CSV_GOOD)
    opts = table.Options(name="w", frame="frame", agent="agent", x="x", y="y", units="m",
                         dt=0.1, history=1, future=1, val_frac=0.0, test_frac=0.0)
    table.prepare([p], tmp_path, opts, progress=False)
    before = snapshot(tmp_path / "w")
    with pytest.raises(PrepareError) as e:
        table.prepare([p], tmp_path, replace(opts, history=6, future=6), progress=False,
                      force=True)
    assert str(e.value).startswith(f"{p}: no window of 12 steps (--history 6 + --future 6)")
    assert "the longest recording spans" in str(e.value)
    assert snapshot(tmp_path / "w") == before


@pytest.mark.parametrize("encoding", ["utf-16", "utf-16-le"])
def test_utf16_csv_is_named_as_such(encoding, tmp_path):
    p = tmp_path / "walk.csv"
    p.write_bytes(CSV_GOOD.encode(encoding))
    opts = table.Options(name="w", frame="frame", agent="agent", x="x", y="y", units="m",
                         dt=0.1, history=1, future=1)
    with pytest.raises(PrepareError,
                       match=r"walk\.csv:1: not UTF-8 text: its first line is UTF-16") as e:
        table.prepare([p], tmp_path / "out", opts, progress=False)
    assert "\x00" not in str(e.value)


def test_a_folder_given_as_input_is_named_a_folder(tmp_path):
    opts = table.Options(name="w", frame="frame", agent="agent", x="x", y="y", units="m",
                         dt=0.1, history=1, future=1)
    with pytest.raises(PrepareError, match=r": is a folder, not a file$"):
        table.prepare([tmp_path], tmp_path / "out", opts, progress=False)


def test_a_table_in_another_unit_than_declared_is_refused(tmp_path):
    """Walkers at 1.4 m/s written in millimetres and read as metres would move at 1400 m/s:
    refused, naming the file and the likely cause; the same table in metres prepares, and
    so does the mm table read at a dt that makes it plausible (the check is on speed)."""
    rows = ["frame,agent,x,y"] + [f"{t},{a},{a * 5000 + 140 * t},{a * 3000}"
                                   for t in range(4) for a in (1, 2)]  # 1.4 m/s at dt 0.1
    mm, m = tmp_path / "walk_mm.csv", tmp_path / "walk_m.csv"
    mm.write_text("\n".join(rows) + "\n")
    m.write_text("\n".join(r if i == 0 else ",".join(
        [*r.split(",")[:2], *(str(float(v) / 1000) for v in r.split(",")[2:])])
        for i, r in enumerate(rows)) + "\n")
    opts = table.Options(name="w", frame="frame", agent="agent", x="x", y="y", units="m",
                         dt=0.1, history=1, future=1, val_frac=0.0, test_frac=0.0)
    with pytest.raises(PrepareError) as e:
        table.prepare([m, mm], tmp_path / "out", opts, progress=False)
    msg = str(e.value)
    assert msg.startswith(f"{mm}: its tracks move at a median 1400 m/s with --units m"), msg
    assert "is the table in another unit" in msg
    assert not (tmp_path / "out").exists()
    with pytest.raises(PrepareError, match=r"median 1400 m/s with --units m and --dt 0.1 s"):
        table.prepare([mm], tmp_path / "out", replace(opts, resample_dt=0.2), progress=False)
    table.prepare([m], tmp_path / "ok", opts, progress=False)
    table.prepare([mm], tmp_path / "slow", replace(opts, dt=100.0), progress=False)
