"""Bad input to evaluate / check-submission / plot errors: one line naming file:line, rc 2.

On the synthetic dataset (tests/conftest.py), so these run without the real data: nothing to
score (the submit split), an empty class, binary or non-UTF-8 files, and which line of a
broken file is named (the first offending one, read without reading the rest).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from grip_lightning.data.contract import load_split
from grip_lightning.deploy.predictor import Predictor
from grip_lightning.eval import submission
from grip_lightning.eval.evaluate import evaluate_files, evaluate_predictor, format_evaluation
from grip_lightning.eval.metrics import CLASS_WEIGHTS
from grip_lightning.eval.submission import (
    check_submission,
    export_ground_truth,
    read_frames,
    read_objects,
    write_submission,
)
from grip_lightning.prep import PrepareError

F = 6


def grip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "grip_lightning.cli", *args],
                          capture_output=True, text=True)


def one_line_error(r: subprocess.CompletedProcess, pattern: str) -> None:
    """rc 2 and a single ``grip: error:`` line matching ``pattern`` (no traceback)."""
    import re

    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("grip: error: ") and r.stderr.strip().count("\n") == 0, r.stderr
    assert re.search(pattern, r.stderr), r.stderr


@pytest.fixture(scope="module")
def files(synthetic_scenes: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The synthetic test split as ground truth, objects and a constant-velocity submission."""
    out = tmp_path_factory.mktemp("files")
    arrays = load_split(synthetic_scenes, "test")
    gt, objects = export_ground_truth(arrays, out, "test")
    rows = Predictor.from_model("constant_velocity", arrays.history, F).predict_split(arrays)
    return {"gt": gt, "objects": objects, "pred": write_submission(rows, out / "pred.txt")}


def _write(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


# -- a metric over no data is an error, never a printed NaN --------------------------------
def test_submit_split_is_refused_and_earlier_json_kept(tmp_path, synthetic_scenes):
    data = ["--data", str(synthetic_scenes), "--split", "submit"]
    e = tmp_path / "e.json"
    e.write_text('{"good": 1}')
    r = grip("evaluate", "--model", "constant_velocity", *data, "--json", str(e))
    one_line_error(r, r"submit\.parquet: split 'submit' has no ground-truth future to score")
    assert "nan" not in r.stdout.lower() and e.read_text() == '{"good": 1}'
    png = tmp_path / "err.png"
    r = grip("plot", "errors", "--model", "constant_velocity", *data, "--out", str(png))
    one_line_error(r, r"submit\.parquet: split 'submit' has no ground-truth future")
    assert not png.exists()
    r = grip("plot", "errors", *data, "--out", str(png))  # no model at all: rc 2 as well
    one_line_error(r, "give at least one --ckpt or --model")


def test_good_evaluation_json_is_strict(tmp_path, synthetic_scenes):
    e = tmp_path / "e.json"
    r = grip("evaluate", "--model", "constant_velocity", "--data", str(synthetic_scenes),
             "--split", "test", "--json", str(e))
    assert r.returncode == 0, r.stderr

    def refuse(name: str) -> None:
        raise AssertionError(f"{name} in JSON")

    ev = json.loads(e.read_text(), parse_constant=refuse)
    assert ev["metrics"]["wsade"] > 0


def test_predictor_on_split_without_truth_raises(synthetic_scenes):
    arrays = load_split(synthetic_scenes, "submit")
    p = Predictor.from_model("constant_velocity", arrays.history, F)
    with pytest.raises(PrepareError, match=r"x\.parquet: split 'x' has no ground-truth"):
        evaluate_predictor(p, arrays, source="x.parquet")


def test_files_with_nothing_are_refused_and_an_absent_class_is_left_out(tmp_path, files):
    n_seq = len(read_objects(files["objects"]))
    nobody = _write(tmp_path / "nobody.txt", ["424242"] * n_seq)
    with pytest.raises(PrepareError, match=r"test_gt\.txt: none of the \d+ objects listed in "
                       r".*nobody\.txt has ground truth.*nothing to score"):
        evaluate_files(files["pred"], files["gt"], nobody)
    # vehicles only (as NGSIM): no pedestrian / bicycle figure at all, never a nan; the WS*
    # figures weigh the absent classes 0, as the official rule's fixed weights do
    gt = read_frames(files["gt"], extra_columns_ok=True).rows
    vehicles = set(gt.filter(gt["object_type"] <= 2)["object_id"].to_list())
    lines = [" ".join(i for i in ln.split() if int(i) in vehicles)
             for ln in files["objects"].read_text().splitlines()]
    only_v = _write(tmp_path / "vehicles.txt", lines)
    ev = evaluate_files(files["pred"], files["gt"], only_v)
    assert set(ev.ade_per_step) == {"vehicle"}
    assert {k for k in ev.metrics if k[:4] in ("ade_", "fde_")} == {"ade_vehicle",
                                                                   "fde_vehicle"}
    assert ev.counts["classes_without_ground_truth"] == "bicycle, pedestrian"
    assert ev.metrics["wsade"] == pytest.approx(CLASS_WEIGHTS[0] * ev.metrics["ade_vehicle"])
    assert "nan" not in format_evaluation(ev)
    json.dumps(ev.as_dict(), allow_nan=False)


# -- binary, non-UTF-8 and endless lines -----------------------------------------------------
def test_binary_prediction_file_is_one_line_error(tmp_path, files, synthetic_scenes):
    junk = tmp_path / "junk.bin"
    junk.write_bytes(bytes(range(256)) * 64)  # every byte, \x1f and invalid UTF-8 included
    r = grip("evaluate", "--pred", str(junk), "--gt", str(files["gt"]),
             "--objects", str(files["objects"]))
    one_line_error(r, r"junk\.bin:1: ")
    r = grip("check-submission", str(junk), "--data", str(synthetic_scenes), "--split", "test")
    one_line_error(r, r"junk\.bin:1: ")


@pytest.mark.parametrize("which", ["pred", "gt", "objects"])
def test_non_utf8_line_is_named(which, tmp_path, files):
    data = files[which].read_bytes().split(b"\n")
    data[2] = data[2] + b" \xe9"  # Latin-1 e-acute on line 3
    bad = tmp_path / f"bad_{which}.txt"
    bad.write_bytes(b"\n".join(data))
    args = {**files, which: bad}
    with pytest.raises(PrepareError, match=rf"bad_{which}\.txt:3: not UTF-8 text \(byte 0xe9"):
        evaluate_files(args["pred"], args["gt"], args["objects"])


def test_endless_line_and_bad_parquet(tmp_path, files):
    endless = tmp_path / "endless.txt"
    endless.write_bytes(files["pred"].read_bytes()[:200].rsplit(b"\n", 1)[0] + b"\n"
                        + b"7" * 100_000)
    line = endless.read_text().count("\n") + 1
    with pytest.raises(PrepareError, match=rf"endless\.txt:{line}: line longer than 4096"):
        evaluate_files(endless, files["gt"], files["objects"])
    fake = tmp_path / "fake.parquet"
    fake.write_bytes(b"PAR1 not really" * 100)
    with pytest.raises(PrepareError, match=r"fake\.parquet: not a readable Parquet file"):
        evaluate_files(fake, files["gt"], files["objects"])


# -- the first offending line is the one named, read without the rest ----------------------
def _mid_frame_line(lines: list[str], start: int) -> int:
    """0-based index >= start of a line whose frame continues from the line before it."""
    return next(i for i in range(start, len(lines))
                if lines[i].split()[0] == lines[i - 1].split()[0]
                and i + 1 < len(lines) and lines[i + 1].split()[0] == lines[i].split()[0])


def test_wrong_frame_id_is_reported_at_its_line(tmp_path, files, synthetic_scenes):
    lines = files["pred"].read_text().splitlines()
    i = _mid_frame_line(lines, 99)
    f = lines[i].split()
    lines[i] = " ".join(["999999", *f[1:]])
    bad = _write(tmp_path / "bad.txt", lines)
    with pytest.raises(PrepareError, match=rf"bad\.txt:{i + 1}: frame 999999 belongs to no "
                       "sequence here"):
        evaluate_files(bad, files["gt"], files["objects"])
    with pytest.raises(PrepareError, match=rf"bad\.txt:{i + 1}: frame 999999 where frame "
                       r"\d+ was expected"):
        check_submission(bad, load_split(synthetic_scenes, "test"), F)


def test_check_submission_names_the_first_bad_line(tmp_path, files, synthetic_scenes):
    arrays = load_split(synthetic_scenes, "test")
    lines = files["pred"].read_text().splitlines()
    f = lines[4].split()  # line 5: wrong type
    f[2] = "5" if f[2] != "5" else "1"
    lines[4] = " ".join(f)
    i = _mid_frame_line(lines, 49)  # a later line: an object not scored there
    g = lines[i].split()
    lines[i] = " ".join([g[0], "424242", *g[2:]])
    with pytest.raises(PrepareError, match=r"bad\.txt:5: object \d+ has type"):
        check_submission(_write(tmp_path / "bad.txt", lines), arrays, F)


def test_bad_early_line_stops_the_read(tmp_path, files, monkeypatch):
    head = files["pred"].read_text().splitlines()[:3]
    big = tmp_path / "big.txt"
    with big.open("w") as out:  # line 4 is bad; 8 MB follow that must not be read
        out.write("\n".join([*head, "garbage here"]) + "\n")
        out.write(("1 2 3 4.0 5.0\n" * 1000) * 600)
    read = []
    real_open = Path.open

    class Counting:
        """The opened file, counting the bytes its reader asks for."""

        def __init__(self, f) -> None:  # noqa: ANN001
            self.f = f

        def readline(self, limit: int = -1) -> bytes:
            b = self.f.readline(limit)
            read.append(len(b))
            return b

        def __enter__(self) -> Counting:
            return self

        def __exit__(self, *exc: object) -> None:
            self.f.close()

    def counting_open(self: Path, *args, **kwargs):  # noqa: ANN202
        f = real_open(self, *args, **kwargs)
        return Counting(f) if self.name == big.name else f

    monkeypatch.setattr(Path, "open", counting_open)
    with pytest.raises(PrepareError, match=r"big\.txt:4: expected 5 whitespace-separated"):
        read_frames(big)
    assert 0 < sum(read) < 1000
    assert submission.MAX_LINE_BYTES < 1 << 16  # what bounds the memory of a garbage line
