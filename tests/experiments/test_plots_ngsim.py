"""NGSIM figures: error by position along the road, several models in one scenes figure, and
the D_close sweep file.

The location bins are checked against a plain loop over hand-made scenes, and end to end
(``grip plot location``) against a constant-velocity forecast computed here in numpy on a
small synthetic NGSIM recording prepared by ``grip prepare ngsim``'s code.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from grip_lightning.cli.main import main
from grip_lightning.data.contract import SceneArrays, load_split
from grip_lightning.deploy.predictor import Predictor
from grip_lightning.eval import figures
from grip_lightning.experiments import sweep
from grip_lightning.models import GripPP
from grip_lightning.prep import ngsim
from grip_lightning.train.module import GripModule

FT = 0.3048
REPO = Path(__file__).resolve().parents[2]


def grip(argv: list, capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """``grip ARGV`` in this process: (exit status, stdout, stderr)."""
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:
        rc = int(e.code)
    out = capsys.readouterr()
    return rc, out.out, out.err


# ------------------------------------------------------------------ hand-made scenes
def handmade(seed: int = 0) -> tuple[SceneArrays, np.ndarray]:
    """Four scenes (history 3, future 4 at 0.5 s: horizons 1 s and 2 s), agents spread over
    -90..90 ft of their centre, plus the awkward cases: an agent exactly at +90 ft, one
    beyond it, an unscored one, one without truth at 2 s, one with no prediction, and a
    scene whose centre is missing at the last observed step (skipped)."""
    rng = np.random.default_rng(seed)
    h, f = 3, 4
    sizes = [5, 4, 3, 2]
    a_n = sum(sizes)
    pos = np.zeros((a_n, h + f, 2), np.float32)
    valid = np.ones((a_n, h + f), bool)
    center = np.zeros(a_n, bool)
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    for s in range(4):
        lo, hi = offsets[s], offsets[s + 1]
        center[lo] = True
        cy = 100.0 * s + 7.0
        dy = rng.uniform(-85, 85, hi - lo) * FT
        dy[0] = 0.0
        for t in range(h + f):
            pos[lo:hi, t, 0] = rng.uniform(0, 12, hi - lo)
            pos[lo:hi, t, 1] = cy + dy + 2.0 * (t - (h - 1))
    dy = pos[:, h - 1, 1] - np.repeat(pos[offsets[:-1], h - 1, 1], sizes)
    pos[1, :, 1] += (90 * FT - dy[1]).astype(np.float32)  # exactly at the front edge
    pos[2, :, 1] += (95 * FT - dy[2]).astype(np.float32)  # beyond it: "outside"
    scored = np.ones(a_n, bool)
    scored[3] = False
    valid[6, h + 3] = False  # no ground truth at 2 s (step 4 of the future)
    valid[offsets[3], h - 1] = False  # scene 3's centre unseen at the last step
    pos[~valid] = 0.0
    pred = pos[:, h:].astype(np.float64) + rng.normal(0, 1.0, (a_n, f, 2))
    pred[7] = np.nan  # not predicted
    arrays = SceneArrays(
        pos=pos, valid=valid, agent_type=np.ones(a_n, np.int64),
        agent_id=np.arange(a_n, dtype=np.int64), scored=scored,
        offsets=offsets.astype(np.int64), scene_id=np.arange(4, dtype=np.int64),
        start_frame=np.zeros(4, np.int64), source=["s"] * 4, history=h, dt_seconds=0.5,
        center=center)
    return arrays, pred


def reference_bins(arrays: SceneArrays, pred: np.ndarray, steps: dict[int, int]) -> dict:
    """Per (bin, horizon): count and RMSE, by a plain loop (15 ft bins over -90..90 ft)."""
    h = arrays.history
    sums: dict = {}
    for s in range(arrays.num_scenes):
        lo, hi = arrays.offsets[s], arrays.offsets[s + 1]
        cs = [a for a in range(lo, hi) if arrays.center[a] and arrays.valid[a, h - 1]]
        if not cs:
            continue
        cy = float(arrays.pos[cs[0], h - 1, 1])
        for a in range(lo, hi):
            if not (arrays.scored[a] and arrays.valid[a, h - 1]):
                continue
            off_ft = (float(arrays.pos[a, h - 1, 1]) - cy) / FT
            if not -90 - 1e-3 <= off_ft <= 90 + 1e-3:
                continue
            b = min(int(math.floor((off_ft + 90) / 15)), 11)
            for sec, k in steps.items():
                if not arrays.valid[a, h + k] or not np.isfinite(pred[a, k]).all():
                    continue
                d = pred[a, k] - arrays.pos[a, h + k]
                n, sq = sums.get((b, sec), (0, 0.0))
                sums[(b, sec)] = (n + 1, sq + float(d @ d))
    return {key: (n, math.sqrt(sq / n)) for key, (n, sq) in sums.items()}


def test_location_bins_match_a_plain_loop() -> None:
    arrays, pred = handmade()
    got = figures.location_errors(arrays, pred)
    assert got.horizons_s == [1, 2]
    ref = reference_bins(arrays, pred, {1: 1, 2: 3})
    assert ref, "the hand-made scenes give figures"
    for b in range(12):
        for j, sec in enumerate(got.horizons_s):
            n, rmse = ref.get((b, sec), (0, None))
            assert got.count[b, j] == n
            if n:
                assert got.rmse[b, j] == pytest.approx(rmse, rel=1e-9)
            else:
                assert np.isnan(got.rmse[b, j])
    assert got.count[11].sum() >= 1  # the agent exactly at +90 ft is in the last bin
    assert got.outside == 1  # the one at +95 ft
    # the edges-m argument: 2 bins of 90 ft give the pooled figures of the 12
    two = figures.location_errors(arrays, pred, np.array([-90, 0, 90]) * FT)
    assert two.count[:, 0].sum() == got.count[:, 0].sum()


def test_empty_bins_are_left_out_of_json_and_figure() -> None:
    arrays, pred = handmade()
    bins = figures.location_errors(arrays, pred)
    assert (bins.agents == 0).any(), "some of the 12 bins are empty here"
    d = bins.as_dict()
    text = json.dumps(d, allow_nan=False)  # raises on a nan
    assert "NaN" not in text
    listed = {(b["lo_ft"], b["hi_ft"]) for b in d["bins"]}
    assert len(listed) == int((bins.agents > 0).sum())
    for b in d["bins"]:
        assert b["agents"] > 0 and all(v["count"] > 0 for v in b["horizons"].values())
    # agent 6 has no truth at 2 s: its bin holds fewer 2 s figures than agents
    assert any(b["horizons"].get("2s", {"count": 0})["count"] < b["agents"] for b in d["bins"])
    fig = figures.location_figure(bins)
    lines = fig.axes[0].get_lines()
    assert len(lines) == 2
    for line in lines:
        y = np.asarray(line.get_ydata(), dtype=float)
        assert np.isfinite(y).all() and 0 < len(y) < 12


def test_whole_second_steps() -> None:
    assert figures.whole_second_steps(25, 0.2) == {1: 4, 2: 9, 3: 14, 4: 19, 5: 24}
    assert figures.whole_second_steps(6, 0.5) == {1: 1, 2: 3, 3: 5}
    assert figures.whole_second_steps(1, 0.5) == {}


def test_no_centre_column_is_a_contract_error() -> None:
    from grip_lightning.data.errors import ContractError

    arrays, pred = handmade()
    arrays.center = None
    with pytest.raises(ContractError, match="center"):
        figures.location_errors(arrays, pred)


# ------------------------------------------------------------------ synthetic NGSIM, CLI
def _raw_rows(t0: int = 1113433135300, first: int = 11, frames: int = 1200) -> list[str]:
    """Raw NGSIM text (18 fields, feet): 40 vehicles in 6 lanes, staggered entries."""
    out = []
    for v in range(1, 41):
        lane = v % 6 + 1
        enter = first + (v * 37) % 900
        speed = 40 + v % 7
        for f in range(enter, min(enter + 300 + v % 5 * 20, first + frames)):
            x = 12 * (lane - 0.5) + 0.3 * math.sin(f / 50 + v)
            y = (f - enter) * speed / 10 * (1 + 0.02 * math.sin(f / 30 + v)) + (v % 3) * 20
            out.append("  ".join([
                str(v), str(f), "400", str(t0 + 100 * f), f"{x:.3f}", f"{y:.3f}",
                "6451203.729", "1873252.549", "15.0", "6.40", str(1 + v % 3), f"{speed:.2f}",
                "0.00", str(lane), "0", "0", "0.00", "0.00"]))
    return out


@pytest.fixture(scope="module")
def ngsim_like(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("ngsim_like")
    raw = d / "trajectories-0400-0415.txt"
    raw.write_text("\n".join(_raw_rows()) + "\n")
    ngsim.prepare(raw, d / "out", progress=False)
    return d / "out" / "ngsim"


def test_cli_location_matches_constant_velocity_in_numpy(ngsim_like, tmp_path, capsys) -> None:
    out, js = tmp_path / "loc.png", tmp_path / "loc.json"
    rc, stdout, err = grip(["plot", "location", "--model", "constant_velocity", "--data",
                            ngsim_like, "--split", "test", "--out", out, "--json", js], capsys)
    assert rc == 0, err
    assert out.stat().st_size > 5_000
    d = json.loads(js.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    assert d["metric"] == "rmse" and d["unit"] == "m"
    arrays = load_split(ngsim_like, "test")
    h = arrays.history
    # constant velocity, independently: last observed + k * (last - previous)
    vel = arrays.pos[:, h - 1] - arrays.pos[:, h - 2]
    k = np.arange(1, arrays.steps - h + 1)[None, :, None]
    pred = arrays.pos[:, h - 1][:, None].astype(np.float64) + k * vel[:, None]
    assert arrays.valid[:, h - 2 : h].all()  # the formula above needs both steps
    steps = {1: 4, 2: 9, 3: 14, 4: 19, 5: 24}
    ref = reference_bins(arrays, pred, steps)
    assert d["bins"], "figures over the synthetic test split"
    for b in d["bins"]:
        bi = int(round((b["lo_ft"] + 90) / 15))
        for key, v in b["horizons"].items():
            n, rmse = ref[(bi, int(key[:-1]))]
            assert v["count"] == n
            assert v["rmse_m"] == pytest.approx(rmse, rel=1e-4, abs=1e-5)
    assert sum(b["agents"] for b in d["bins"]) == sum(n for (_, s), (n, _) in ref.items()
                                                      if s == 1)
    # the printed table lists each non-empty bin with its agents
    rows = [ln for ln in stdout.splitlines() if ln.startswith("  [")]
    assert len(rows) == len(d["bins"])
    assert [int(r.split()[2]) for r in rows] == [b["agents"] for b in d["bins"]]


def test_cli_location_without_centres_is_one_line(synthetic_scenes, tmp_path, capsys) -> None:
    out = tmp_path / "loc.png"
    rc, _, err = grip(["plot", "location", "--model", "constant_velocity", "--data",
                       synthetic_scenes, "--out", out], capsys)
    assert rc == 2
    assert err.startswith(f"grip: error: {Path(synthetic_scenes) / 'test.parquet'}: no `center` "
                          "column")
    assert err.count("\n") == 1 and not out.exists()


def test_world_predictions_align_with_predict_split(ngsim_like) -> None:
    arrays = load_split(ngsim_like, "val")
    p = Predictor.from_model("constant_velocity", arrays.history, arrays.steps - arrays.history)
    world = figures.world_predictions(p, arrays, batch_size=7)
    rows = p.predict_split(arrays)
    row_of = {(int(s), int(a)): r for s in range(arrays.num_scenes)
              for r, a in enumerate(arrays.agent_id) if arrays.offsets[s] <= r
              < arrays.offsets[s + 1]}
    scene_index = {int(sid): i for i, sid in enumerate(arrays.scene_id)}
    for r in rows.iter_rows(named=True):
        a = row_of[(scene_index[r["scene_id"]], r["agent_id"])]
        assert world[a, r["step"] - 1] == pytest.approx([r["x"], r["y"]], abs=1e-9)
    assert np.isfinite(world[arrays.scored]).all()


# ------------------------------------------------------------------ several models, one figure
def _batch() -> SimpleNamespace:
    g = torch.Generator().manual_seed(0)
    return SimpleNamespace(
        pos=torch.randn(2, 3, 5, 2, generator=g), valid=torch.ones(2, 3, 5, dtype=torch.bool),
        agent_mask=torch.ones(2, 3, dtype=torch.bool),
        scored=torch.tensor([[True, True, False], [True, True, True]]),
        agent_type=torch.tensor([[1, 3, 4], [2, 1, 5]]), scene_id=torch.tensor([7, 8]),
        history=3)


def test_scenes_figure_models_one_style_per_model_and_legend() -> None:
    g = torch.Generator().manual_seed(1)
    preds = {name: torch.randn(2, 3, 2, 2, generator=g)
             for name in ("ngsim_grip_pp", "cs_lstm", "constant_velocity")}
    colours = figures.model_colours({"ngsim_grip_pp": "grip_pp", "cs_lstm": "cs_lstm",
                                   "constant_velocity": "constant_velocity"})
    assert colours == {"ngsim_grip_pp": "gold", "cs_lstm": "green",
                       "constant_velocity": "tab:blue"}
    fig = figures.scenes_figure_models(_batch(), preds, colours, n=2, cols=2)
    # one legend for the figure (a legend per panel repeated itself and hid trajectories)
    assert all(ax.get_legend() is None for ax in fig.axes) and len(fig.legends) == 1
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert legend[:5] == ["history", "ground truth", *preds]
    handles = {h.get_label(): h.get_color() for h in fig.legends[0].legend_handles}
    assert all(handles[m] == colours[m] for m in preds)
    for ax in fig.axes:
        styles: dict[str, set] = {}
        for line in ax.get_lines():
            if line.get_label().lstrip("_") in preds:
                styles.setdefault(line.get_label().lstrip("_"), set()).add(
                    (line.get_color(), line.get_linestyle()))
        assert set(styles) == set(preds)
        assert all(len(s) == 1 and next(iter(s))[1] == "--" for s in styles.values())
        assert len({next(iter(s)) for s in styles.values()}) == 3  # one style per model
        # the baseline under the learned forecasts
        z = {ln.get_label().lstrip("_"): ln.get_zorder() for ln in ax.get_lines()
             if ln.get_label().lstrip("_") in preds}
        assert z["constant_velocity"] < min(z["ngsim_grip_pp"], z["cs_lstm"])
    # scene 7's third agent is not scored: no forecast of it is drawn
    n_pred = sum(1 for ln in fig.axes[0].get_lines() if ln.get_label().lstrip("_") in preds)
    assert n_pred == 2 * 3


def test_model_colours_each_once() -> None:
    c = figures.model_colours({"a": "grip_pp", "b": "grip_pp", "c": "constant_velocity",
                             "d": "other"})
    assert c["a"] == "gold" and c["c"] == "tab:blue"
    assert len(set(c.values())) == 4
    assert figures.model_kind(GripPP(hidden_channels=8, r=2, num_seq2seq=1)) == "grip_pp"


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    module = GripModule(GripPP(hidden_channels=8, r=2, num_seq2seq=1, num_blocks=1))
    path = tmp_path_factory.mktemp("ckpt") / "tiny.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "datamodule_hyper_parameters": {"d_close": 12.0}}, path)
    return path


def test_cli_plot_scenes_several_models_apolloscape(synthetic_scenes, tiny_ckpt, tmp_path,
                                                    capsys) -> None:
    rc, out, err = grip(["plot", "scenes", "--ckpt", tiny_ckpt, "--model", "constant_velocity",
                         "--data", synthetic_scenes, "--n", "2", "--cols", "2", "--out",
                         tmp_path], capsys)
    assert rc == 0, err
    target = tmp_path / "scenes_tiny+constant_velocity_test.png"
    assert target.stat().st_size > 10_000
    assert out.strip() == f"{target}: 2 scenes, tiny (gold --), constant_velocity (tab:blue --)"
    # one model: the figure and its name as before
    rc, out, err = grip(["plot", "scenes", "--model", "constant_velocity", "--data",
                         synthetic_scenes, "--n", "2", "--out", tmp_path], capsys)
    assert rc == 0, err
    assert out.strip() == f"{tmp_path / 'scenes_constant_velocity_test.png'}: 2 scenes"


def test_cli_plot_scenes_needs_a_model(synthetic_scenes, tmp_path, capsys) -> None:
    rc, _, err = grip(["plot", "scenes", "--data", synthetic_scenes, "--out", tmp_path], capsys)
    assert rc == 2 and err == "grip: error: plot scenes: give at least one --ckpt or --model\n"


# ------------------------------------------------------------------ the D_close sweep file
def test_ngsim_d_close_sweep_file_loads(monkeypatch) -> None:
    monkeypatch.chdir(REPO)  # base_config is relative to the repository root
    spec = sweep.load_spec("sweeps/ngsim_d_close.yaml")
    assert spec.base_config == Path("configs/ngsim_grip_pp.yaml")
    assert spec.sampler["name"] == "grid" and spec.seeds == [0, 1, 2]
    (p,) = spec.params
    assert p.path == "data.d_close" and p.choices == [0.0, 7.62, 15.24]
    assert [round(c / FT) for c in p.choices] == [0, 25, 50]
    assert spec.n_trials == len(p.choices) and spec.metric == "val/rmse_5s"
