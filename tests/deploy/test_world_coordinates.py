"""World coordinates of UTM size (x ~ 4.4e6 m, y ~ -3e6 m) stay exact: ``grip prepare``
stores the raw values (float64), and a forecast of a scene out there is the forecast of the
same scene near the origin, shifted, to float32 rounding of the centred positions (float32
positions used to lose up to 0.25 m there and move a forecast by metres).

The real ApolloScape recordings, shifted as text (exact decimals), go through prepare, the
batch path (``grip predict``, ``Predictor.predict_split`` of a random GRIP++), the files
(Parquet predictions, submission text, ground truth) and the one-scene path
(``Predictor.predict``)."""

from __future__ import annotations

from decimal import Decimal
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch
from conftest import grip_in_process

from grip_lightning.data.contract import load_split
from grip_lightning.data.online import scene_arrays
from grip_lightning.deploy.predictor import Predictor
from grip_lightning.eval.submission import read_frames
from grip_lightning.models import GripPP
from grip_lightning.prep import apolloscape

SHIFT = (Decimal(4_400_000), Decimal(-3_000_000))
SHIFT_F = np.array([float(SHIFT[0]), float(SHIFT[1])])
#: float32 rounding of centred values (tens of metres: ulp ~4e-6 m) through a forecast;
#: float32 world values would be off by up to 0.25 m here
TOL_M = 1e-4
RECORDINGS = 4  # by-file splits need 3 at least


def _copy(src: Path, dest: Path, shift: tuple[Decimal, Decimal] | None) -> Path:
    """``RECORDINGS`` recordings and the test input of ``src`` into ``dest``, x and y moved
    by ``shift`` in the text itself (exact decimals, as a survey's UTM file would hold)."""
    names = sorted(p.name for p in (src / "prediction_train").glob("*.txt"))[:RECORDINGS]
    files = [f"prediction_train/{n}" for n in names] + ["prediction_test/prediction_test.txt"]
    for rel in files:
        out = dest / rel
        out.parent.mkdir(parents=True, exist_ok=True)
        lines = []
        for line in (src / rel).read_text().splitlines():
            f = line.split()
            if shift is not None and len(f) >= 5:
                f[3], f[4] = str(Decimal(f[3]) + shift[0]), str(Decimal(f[4]) + shift[1])
            lines.append(" ".join(f))
        out.write_text("\n".join(lines) + "\n")
    return dest


@pytest.fixture(scope="module")
def folders(apollo_raw: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Prepared folders of the same recordings: ``near`` as recorded, ``far`` shifted."""
    root = tmp_path_factory.mktemp("world")
    out = {}
    for name, shift in (("near", None), ("far", SHIFT)):
        raw = _copy(apollo_raw, root / f"raw_{name}", shift)
        apolloscape.prepare(raw, root / name, progress=False)
        out[name] = root / name / apolloscape.DATASET
    out["raw_far"] = root / "raw_far"
    return out


def _raw_xy(raw: Path) -> np.ndarray:
    """Every x and y of the raw text, parsed as float64 (what exact means)."""
    vals = []
    for p in sorted(raw.rglob("*.txt")):
        a = np.loadtxt(p, ndmin=2)
        vals.append(a[:, 3:5])
    return np.concatenate(vals)


def _net() -> GripPP:
    """A small GRU GripPP with random weights (and BatchNorm statistics), fixed seed."""
    torch.manual_seed(0)
    net = GripPP(hidden_channels=16, r=4, num_seq2seq=1, num_blocks=1)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(torch.randn_like(p) * 0.1)
        for name, b in net.named_buffers():
            if name.endswith("running_var"):
                b.copy_(torch.rand_like(b) + 0.5)
    return net.eval()


def test_prepare_keeps_the_raw_values_exactly(folders):
    raw = _raw_xy(folders["raw_far"])
    assert raw[:, 0].min() > 4.3e6 and raw[:, 1].max() < -2.9e6
    for split in ("train", "val", "test", "submit"):
        near, far = load_split(folders["near"], split), load_split(folders["far"], split)
        assert far.pos.dtype == np.float64
        v = far.valid
        assert np.array_equal(v, near.valid)
        for k in range(2):  # every stored value is a raw value, bit for bit
            assert np.isin(far.pos[..., k][v], raw[:, k]).all(), split
        # and it is the one of the same row: the recorded value, shifted
        assert np.abs(far.pos[v] - near.pos[v] - SHIFT_F).max() < 1e-6, split


def _rows(path: Path) -> pl.DataFrame:
    return pl.read_parquet(path).sort("scene_id", "step", "agent_id")


def test_grip_predict_and_its_files_move_with_the_scene(folders, tmp_path, capsys):
    """The batch path through the CLI: Parquet rows and the submission text of the far
    scenes are the near ones shifted; export-gt writes the raw values."""
    got = {}
    for name in ("near", "far"):
        for split, suffix in (("test", "parquet"), ("submit", "txt")):
            out = tmp_path / f"{name}_{split}.{suffix}"
            rc, _, err = grip_in_process(["predict", "--model", "constant_velocity", "--data",
                                          folders[name], "--split", split, "--out", out],
                                         capsys)
            assert rc == 0, err
            got[name, split] = out
    near, far = _rows(got["near", "test"]), _rows(got["far", "test"])
    assert near.height == far.height > 1000
    assert far["x"].dtype == pl.Float64
    dx = (far["x"].to_numpy() - near["x"].to_numpy()) - SHIFT_F[0]
    dy = (far["y"].to_numpy() - near["y"].to_numpy()) - SHIFT_F[1]
    assert max(np.abs(dx).max(), np.abs(dy).max()) < TOL_M
    # the submission text: 4 decimals of the world coordinates (1e-4 m rounding apart)
    tn, tf = (read_frames(got[n, "submit"]).rows for n in ("near", "far"))
    assert tn.height == tf.height > 1000
    for k, c in enumerate(("x", "y")):
        d = tf[c].to_numpy() - tn[c].to_numpy() - SHIFT_F[k]
        assert np.abs(d).max() < TOL_M + 1.01e-4, c
    # ground truth out of the far folder: the raw values themselves
    rc, _, err = grip_in_process(["export-gt", "--data", folders["far"], "--split", "test",
                                  "--out", tmp_path / "gt"], capsys)
    assert rc == 0, err
    gt = read_frames(tmp_path / "gt" / "test_gt.txt", extra_columns_ok=True).rows
    raw = _raw_xy(folders["raw_far"])
    assert np.isin(gt["x"].to_numpy(), raw[:, 0]).all()
    assert np.isin(gt["y"].to_numpy(), raw[:, 1]).all()


def test_a_grip_pp_forecast_moves_with_the_scene_on_the_batch_path(folders):
    p = Predictor(_net())
    p.lean = lambda: None  # type: ignore[method-assign]  (the batch path only)
    near = p.predict_split(load_split(folders["near"], "test"))
    far = p.predict_split(load_split(folders["far"], "test"))
    assert near.height == far.height > 1000
    assert near["agent_id"].equals(far["agent_id"])
    for k, c in enumerate(("x", "y")):
        d = far[c].to_numpy() - near[c].to_numpy() - SHIFT_F[k]
        assert np.abs(d).max() < TOL_M, c
    # a forecast that moves: the comparison is not of near-constant values
    assert float(near["x"].std() or 0.0) > 1.0


def _history(arrays, scene: int, shift: np.ndarray) -> pl.DataFrame:
    lo, hi = arrays.offsets[scene], arrays.offsets[scene + 1]
    parts = []
    for a in range(lo, hi):
        t = np.flatnonzero(arrays.valid[a, : arrays.history])
        parts.append(pl.DataFrame({
            "agent_id": np.full(len(t), arrays.agent_id[a], np.int64), "frame": 100 + t,
            "agent_type": np.full(len(t), arrays.agent_type[a], np.int64),
            "x": arrays.pos[a, t, 0] + shift[0], "y": arrays.pos[a, t, 1] + shift[1]}))
    return pl.concat(parts)


@pytest.mark.parametrize("path", ["one-scene", "batch"])
def test_predictor_predict_moves_with_the_scene(folders, path):
    """``Predictor.predict`` (the on-line path; a GRU GripPP takes the one-scene path when
    the C kernels are built, else the batch path, which ``batch`` forces)."""
    p = Predictor(_net())
    if path == "batch":
        p.lean = lambda: None  # type: ignore[method-assign]
    elif p.lean() is None:
        pytest.skip("the one-scene path needs the C kernels (a C compiler)")
    arrays = load_split(folders["near"], "test")
    busy = int(np.argmax(arrays.sizes))  # the scene with most agents
    for scene in (busy, 0, arrays.num_scenes - 1):
        hist = _history(arrays, scene, np.zeros(2))
        far_hist = _history(arrays, scene, SHIFT_F)
        # the on-line reader keeps the given values exactly too
        a = scene_arrays(far_hist, 12, 6)
        assert a.pos.dtype == np.float64
        assert np.isin(a.pos[..., 0][a.valid], far_hist["x"].to_numpy()).all()
        near, far = p.predict(hist), p.predict(far_hist)
        assert near.height == far.height > 0
        assert near["agent_id"].equals(far["agent_id"])
        for k, c in enumerate(("x", "y")):
            d = far[c].to_numpy() - near[c].to_numpy() - SHIFT_F[k]
            assert np.abs(d).max() < TOL_M, (scene, c, np.abs(d).max())
