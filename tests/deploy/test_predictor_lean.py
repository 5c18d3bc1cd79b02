"""``Predictor.predict``'s one-scene path (``models.fast.lean``) against the batch path it stands
in for (``predict_split``, what ``grip predict`` runs): the same rows, forecasts to 1e-5 m
(or a few float32 ulps of a large scene's extent)."""

from __future__ import annotations

import copy
import pickle
from dataclasses import fields
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch
import yaml

from grip_lightning.data import online
from grip_lightning.data.contract import load_split
from grip_lightning.data.graph import GraphConfig, fixed_adjacency
from grip_lightning.data.online import scene_arrays
from grip_lightning.deploy.errors import HistoryError
from grip_lightning.deploy.predictor import Predictor
from grip_lightning.models import GripPP
from grip_lightning.models.fast import native
from grip_lightning.models.fast.ensemble import seq2seq_chunks
from grip_lightning.models.fast.lean import (
    COVERS,
    LeanGripPP,
    _any,
    _never,
    scene_graph,
)
from grip_lightning.models.grip_pp import GripPPConfig

pytestmark = pytest.mark.skipif(native.library() is None,
                                reason="the lean path needs the C kernels (a C compiler)")


def _net(seed: int = 0, **kw: object) -> GripPP:
    """A GripPP with random weights everywhere, running statistics and trainable graphs
    included (a fresh net has G_train = 0 and BatchNorm = identity, which would hide their
    handling), the same in every run."""
    torch.manual_seed(seed)
    net = GripPP(**kw)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(torch.randn_like(p) * 0.1)
        for name, b in net.named_buffers():
            if name.endswith("running_var"):
                b.copy_(torch.rand_like(b) + 0.5)
            elif name.endswith("running_mean"):
                b.copy_(torch.randn_like(b) * 0.1)
    return net.eval()


def _batch_path(p: Predictor) -> Predictor:
    """The same net and graph, answering through ``predict_split`` (the lean path off)."""
    ref = Predictor(p.net, p.graph, name=p.name)
    ref.lean = lambda: None  # type: ignore[method-assign]
    return ref


def _history(arrays, scene: int) -> pl.DataFrame:
    """The observed rows of one prepared scene, as on-line input (frame = window step), with
    each agent's length and width (the default net reads them)."""
    lo, hi = arrays.offsets[scene], arrays.offsets[scene + 1]
    parts = []
    for a in range(lo, hi):
        t = np.flatnonzero(arrays.valid[a, : arrays.history])
        parts.append(pl.DataFrame({
            "agent_id": np.full(len(t), arrays.agent_id[a], np.int64), "frame": 100 + t,
            "agent_type": np.full(len(t), arrays.agent_type[a], np.int64),
            "x": arrays.pos[a, t, 0].astype(np.float64),
            "y": arrays.pos[a, t, 1].astype(np.float64),
            "length": np.full(len(t), float(arrays.agent_size[a, 0])),
            "width": np.full(len(t), float(arrays.agent_size[a, 1]))}))
    return pl.concat(parts)


def _comings_and_goings() -> pl.DataFrame:
    """Agents seen throughout, vanished before the last frame, appeared late, with a gap,
    and only at the last frame; rows in no particular order, ids not sorted."""
    tracks = {9: range(6), 4: range(3), 7: range(4, 6), 2: [0, 1, 3, 4, 5], 5: [5],
              11: range(1, 6), 3: [0, 2]}
    rows = [(a, 200 + t, 1 + a % 5, 3.0 * a + 1.1 * t, -2.0 * a + 0.3 * t * t)
            for a, ts in tracks.items() for t in ts]
    return pl.DataFrame(rows[::-1], schema=["agent_id", "frame", "agent_type", "x", "y"],
                        orient="row")


#: float32's relative spacing at 1 (one ulp of a value, relative to it)
ULP32 = float(np.finfo(np.float32).eps)


def _assert_same(a: pl.DataFrame, b: pl.DataFrame, history: pl.DataFrame) -> None:
    """Same rows; forecasts to 1e-5 m, or to 8 float32 ulps of the scene's extent about its
    origin where that is more: the nets compute in float32 relative to it (a scene 150 m
    across rounds to 1.5e-5 m; the batch path itself moves that much with batch size), and
    the two paths sum in orders that depend on the CPU (the C kernels' and the GEMM
    library's blocking): on an AMD EPYC without AVX-512 the position-input net's forecasts
    differ by 4 ulps (1.5e-5 m at 50 m) after its six autoregressive steps."""
    assert a.schema == b.schema
    assert a.drop("x", "y").equals(b.drop("x", "y"))
    seen = history.filter(pl.col("frame") == history["frame"].max())
    for c in ("x", "y"):
        got, want = a[c].to_numpy(), b[c].to_numpy()
        origin = seen[c].mean()
        extent = max(np.abs(history[c].to_numpy() - origin).max(), np.abs(want - origin).max())
        np.testing.assert_allclose(got, want, rtol=0, atol=max(1e-5, 8 * ULP32 * extent))


@pytest.fixture(scope="module")
def scenes(synthetic_scenes) -> dict[str, pl.DataFrame]:
    test = load_split(synthetic_scenes, "test").with_history_only()
    sizes = test.sizes
    big = int(np.argmax(sizes))
    assert sizes[big] > 40
    one = _history(test, big).filter(pl.col("agent_id") == test.agent_id[test.offsets[big]])
    return {"one agent": one, "one row": one.filter(pl.col("frame") == one["frame"].max()),
            "many agents": _history(test, big),
            "comings and goings": _with_sizes(_comings_and_goings(), seed=0)}


@pytest.fixture(scope="module")
def default_net() -> GripPP:
    """The default architecture (configs/apolloscape_grip_pp.yaml's), random weights."""
    cfg = yaml.safe_load((Path(__file__).parents[2] / "configs" / "apolloscape_grip_pp.yaml")
                         .read_text())
    return _net(**cfg["model"]["net"]["init_args"])


@pytest.mark.parametrize("rotations", [1, 2, 3])
@pytest.mark.parametrize("scene", ["one agent", "one row", "many agents", "comings and goings"])
def test_lean_equals_batch_path(default_net, scenes, scene, rotations, monkeypatch):
    default_net.eval_rotations = rotations
    p = Predictor(default_net, GraphConfig())
    calls = []
    real_call = LeanGripPP.__call__
    monkeypatch.setattr(LeanGripPP, "__call__",
                        lambda self, *a: calls.append(1) or real_call(self, *a))
    out = p.predict(scenes[scene])
    assert calls == [1]  # the lean path answered
    ref = _batch_path(p).predict(scenes[scene])
    _assert_same(out, ref, scenes[scene])
    last = scenes[scene].filter(pl.col("frame") == scenes[scene]["frame"].max())
    assert out.height == last.height * default_net.future


@pytest.mark.parametrize("net_kw, graph", [
    ({"input": "position", "batchnorm": False, "residual": False, "trainable_graph": False,
      "rnn_layers": 1, "input_batchnorm": True, "temporal_kernel": 5, "hops": 2},
     GraphConfig(d_close=12.0, hops=2, graph_norm="authors")),
    ({"num_blocks": 0, "rnn_layers": 3, "num_seq2seq": 1, "decoder_residual": False,
      "eval_rotations": 2}, GraphConfig(graph_norm="column_per_hop", max_agents=6)),
    ({"graph_init": "ones", "dropout_at": "decoder", "eval_rotations": 2, "max_agents": 12},
     GraphConfig(d_close=0.0, max_agents=None)),
    ({"canonical_frame": True, "eval_rotations": 2}, GraphConfig()),
    ({"canonical_frame": True, "trainable_graph": False, "eval_rotations": 3}, GraphConfig()),
    ({"canonical_frame": True, "frame_sign": True, "agent_types": 5}, GraphConfig()),
    ({"agent_types": 5, "canonical_frame": True, "eval_rotations": 2, "input_batchnorm": True},
     GraphConfig()),
    ({"agent_types": 3, "num_blocks": 0}, GraphConfig()),
    ({"attention_layers": 2, "attention_heads": 2, "eval_rotations": 3}, GraphConfig()),
    ({"attention_layers": 1, "num_blocks": 0, "canonical_frame": True}, GraphConfig()),
    ({"attention_layers": 1, "time_attention_layers": 2, "attention_heads": 2,
      "eval_rotations": 2}, GraphConfig()),
    ({"time_attention_layers": 1, "attention_heads": 2, "num_blocks": 0}, GraphConfig()),
], ids=["position-nobn-hops2", "noblocks-3layers-cap", "ones-nographedges", "canonical",
        "canonical-nogtrain-3turns", "signed-frame", "types-canonical", "3types-noblocks",
        "attention-2layers-3turns", "attention-noblocks", "time-attention-2turns",
        "time-attention-only-noblocks"])
def test_lean_equals_batch_path_other_architectures(net_kw, graph, scenes):
    net = _net(1, hidden_channels=16, r=4, **{"num_seq2seq": 2, **net_kw})
    p = Predictor(net, graph)
    assert p.lean() is not None
    for name in ("one agent", "comings and goings"):
        _assert_same(p.predict(scenes[name]), _batch_path(p).predict(scenes[name]),
                     scenes[name])


def _with_sizes(history: pl.DataFrame, seed: int) -> pl.DataFrame:
    """``history`` with length and width columns: a size per agent (0.4-12 m), and for some
    agents an earlier row that says otherwise (each agent's latest row counts)."""
    rng = np.random.default_rng(seed)
    history = history.drop("length", "width", strict=False)
    ids = history["agent_id"].unique().sort()
    size = pl.DataFrame({"agent_id": ids, "length": rng.uniform(0.4, 12.0, len(ids)),
                         "width": rng.uniform(0.4, 3.0, len(ids))})
    out = history.join(size, on="agent_id", how="left")
    first = pl.col("frame") == pl.col("frame").min().over("agent_id")
    latest = pl.col("frame") == pl.col("frame").max().over("agent_id")
    return out.with_columns(pl.when(first & ~latest).then(pl.col("length") * 3)
                            .otherwise(pl.col("length")).alias("length"))


@pytest.mark.parametrize("net_kw", [
    {"size_input": True, "eval_rotations": 2, "canonical_frame": True},
    {"size_input": True, "agent_types": 5, "attention_layers": 1, "attention_heads": 2},
], ids=["size-canonical-2turns", "size-types-attention"])
def test_lean_equals_batch_path_with_the_size_input(net_kw, scenes):
    """The one-scene path builds the size channels as the batch path does (after the type
    one-hot), from each agent's latest row; and the sizes move its forecast."""
    net = _net(2, hidden_channels=16, r=4, num_seq2seq=2, **net_kw)
    p = Predictor(net, GraphConfig())
    assert p.lean() is not None
    calls: list[str] = []
    real_call = LeanGripPP.__call__

    def counted(self, *a, **k):  # noqa: ANN001, ANN002, ANN003, ANN202
        calls.append("lean")
        return real_call(self, *a, **k)

    for name in ("one agent", "many agents", "comings and goings"):
        scene = _with_sizes(scenes[name], seed=len(name))
        calls.clear()
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(LeanGripPP, "__call__", counted)
            got = p.predict(scene)
        assert calls, name  # the one-scene path answered
        _assert_same(got, _batch_path(p).predict(scene), scene)
        other = p.predict(scene.with_columns(pl.col("length") * 0.2))
        assert not np.allclose(other["x"].to_numpy(), got["x"].to_numpy(), atol=1e-4), name
    with pytest.raises(HistoryError, match="length"):  # no size columns: one line naming them
        p.predict(scenes["one agent"].drop("length", "width"))


def test_lean_with_two_threads_splits_rows_and_agrees(default_net, scenes):
    """On two threads the recurrent products run on row halves (``LeanGripPP._bmm``)."""
    default_net.eval_rotations = 2
    p = Predictor(default_net, GraphConfig())
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        out = p.predict(scenes["many agents"])
    finally:
        torch.set_num_threads(before)
    _assert_same(out, _batch_path(p).predict(scenes["many agents"]), scenes["many agents"])


@pytest.mark.skipif(native.blas_sgemm() is None, reason="torch without MKL's sgemm_")
@pytest.mark.parametrize("threads", [1, 2, 3])
@pytest.mark.parametrize("net_kw, rows", [
    ({"num_seq2seq": 3, "rnn_layers": 2}, 12), ({"num_seq2seq": 1, "rnn_layers": 1}, 1),
    ({"num_seq2seq": 2, "rnn_layers": 3, "decoder_residual": False}, 7),
    ({"num_seq2seq": 3, "input": "position", "r": 2}, 40)],
    ids=["3nets-2layers", "1net-1layer-1row", "3layers-noresidual", "position-40rows"])
def test_the_fused_seq2seq_call_equals_the_step_by_step_path(net_kw, rows, threads):
    """``native.seq2seq_forward`` (one C call: every net, layer and step, the (net, row)
    range cut into one part a thread) against the same products as torch calls step by
    step, on the same inputs: nets, layers, the decoder residual and row counts that do
    not split evenly."""
    net = _net(3, hidden_channels=16, **{"r": 5, **net_kw})
    lean = LeanGripPP(net)
    th = net.history
    torch.manual_seed(4)
    h, start = torch.randn(rows * th, 16), torch.randn(rows, 2)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        fused = lean._seq2seq(h, rows, th, start)
        steps = lean._seq2seq_in_steps(h, rows, th, start)
    finally:
        torch.set_num_threads(before)
    assert fused.shape == (net.future, rows, 2)
    torch.testing.assert_close(fused, steps, rtol=1e-5, atol=1e-5)
    assert fused.abs().max() > 1e-3  # a forecast, not zeros


@pytest.mark.skipif(native.blas_sgemm() is None, reason="torch without MKL's sgemm_")
@pytest.mark.parametrize("nets, rows", [(3, 12), (3, 1), (2, 5), (1, 7)])
def test_every_cut_of_the_seq2seq_gives_the_same_forecast(nets, rows):
    """``seq2seq_forward`` cuts the (net, row) range into ``chunks`` parts that may span
    nets and split them anywhere: every cut, 1 part to one per row (and more parts than
    rows), on 1 and 2 threads, gives the step-by-step path's forecast."""
    net = _net(3, hidden_channels=16, r=5, num_seq2seq=nets, rnn_layers=2)
    lean = LeanGripPP(net)
    th, c = net.history, 16
    torch.manual_seed(5)
    h, start = torch.randn(rows * th, c), torch.randn(rows, 2)
    steps = lean._seq2seq_in_steps(h, rows, th, start)
    for chunks in range(1, nets * rows + 2):
        for threads in (1, 2):
            _, work = native.seq2seq_sizes(rows, th, c, lean.hid, lean.layers, nets, chunks)
            preds = torch.empty(nets * net.future * rows * 2)
            out = torch.full((net.future * rows * 2,), float("nan"))
            native.call("seq2seq_forward", lean.sgemm, lean.threads_local, h, start,
                        lean.packed, preds, out,
                        torch.full((work,), float("nan")), rows, th, c, lean.hid,
                        lean.layers, nets, net.future, int(lean.residual), chunks, threads)
            torch.testing.assert_close(out.view(net.future, rows, 2), steps, rtol=1e-5,
                                       atol=1e-5, msg=f"{chunks} parts, {threads} threads")
    assert seq2seq_chunks(12, 3, 2) == 2 and seq2seq_chunks(1, 1, 4) == 1
    assert seq2seq_chunks(2, 1, 4) == 2 and seq2seq_chunks(40, 3, 1) == 1


@pytest.mark.skipif(native.blas_sgemm() is None, reason="torch without MKL's sgemm_")
@pytest.mark.parametrize("net_kw, n, r, out_agents", [
    ({}, 12, 1, 12), ({"hops": 2, "temporal_kernel": 5}, 7, 2, 4),
    ({"residual": False, "batchnorm": False}, 1, 3, 1), ({"hidden_channels": 24}, 30, 2, 29)],
    ids=["default-block", "hops2-kernel5-2turns-some-decoded", "noresidual-1agent-3turns",
         "24wide"])
@pytest.mark.parametrize("threads", [1, 2, 3])
def test_the_fused_block_call_equals_the_op_by_op_block(net_kw, n, r, out_agents, threads):
    """``native.block_forward`` (one C call: the 1x1 conv, the graph product, BatchNorm and
    the temporal conv's shifted copies, its product, BatchNorm + residual + ReLU; the agents
    split over the threads) against the same block op by op, on every block of a net with
    random weights and statistics."""
    net = _net(5, **{"num_blocks": 2, **net_kw})
    lean = LeanGripPP(net)
    th, c, k = net.history, net.config.hidden_channels, lean.k
    torch.manual_seed(6)
    h = torch.randn(n * r * th, c)
    gt = torch.rand(n, n * k)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        assert lean.block_threads(n) == min(threads, n)
        for blk in lean.blocks:
            fused = lean._block_forward(blk, h, gt, n, r, th, out_agents)
            steps = lean._block_in_steps(blk, h, gt, n, r, th, out_agents)
            assert fused.shape == (out_agents * r * th, c)
            torch.testing.assert_close(fused, steps, rtol=1e-5, atol=1e-5)
            assert fused.abs().max() > 1e-3
    finally:
        torch.set_num_threads(before)


def test_without_a_blas_sgemm_the_step_by_step_path_answers(default_net, scenes, monkeypatch):
    monkeypatch.setattr(native, "_sgemm", [None])  # as on a torch built without MKL
    monkeypatch.setattr(LeanGripPP, "_seq2seq", None)  # would fail if it were called
    default_net.eval_rotations = 2
    p = Predictor(default_net, GraphConfig())
    assert p.lean() is not None and p.lean().sgemm is None
    for name in ("many agents", "comings and goings"):
        _assert_same(p.predict(scenes[name]), _batch_path(p).predict(scenes[name]),
                     scenes[name])


def test_lean_follows_weight_changes(scenes):
    net = _net(2, hidden_channels=16, r=4, num_seq2seq=2, num_blocks=2)
    p = Predictor(net, GraphConfig())
    scene = scenes["comings and goings"]
    first = p.predict(scene)
    built = p.lean()
    assert p.lean() is built  # kept while nothing changed
    with torch.no_grad():
        net.seq2seq[1].decoder.weight_hh_l0.mul_(1.5)  # in place: its version moves
    changed = p.predict(scene)
    assert p.lean() is not built
    assert not np.allclose(changed["x"], first["x"], atol=1e-4)
    _assert_same(changed, _batch_path(p).predict(scene), scene)
    state = {k: v.clone() * 0.9 for k, v in net.state_dict().items()}
    net.load_state_dict(state, assign=True)  # new tensors, same versions as before
    _assert_same(p.predict(scene), _batch_path(p).predict(scene), scene)
    net.blocks[0].bn_graph.running_var.add_(1.0)
    _assert_same(p.predict(scene), _batch_path(p).predict(scene), scene)
    net.train()
    assert p.lean() is None  # training mode: dropout and batch statistics, the batch path
    net.eval()
    assert p.lean() is not None


def test_lean_predictor_copies_and_pickles(default_net, scenes):
    default_net.eval_rotations = 2
    p = Predictor(default_net, GraphConfig())
    scene = scenes["comings and goings"]
    out = p.predict(scene)
    for other in (copy.deepcopy(p), pickle.loads(pickle.dumps(p))):
        assert other._lean is None  # the cache stays behind, rebuilt on use
        _assert_same(other.predict(scene), out, scene)
        assert other.lean() is not None


def test_kernels_turned_off_take_the_batch_path(default_net, scenes):
    p = Predictor(default_net, GraphConfig())
    scene = scenes["comings and goings"]
    assert p.lean() is not None
    native.set_enabled(False)
    try:
        assert p.lean() is None
        off = p.predict(scene)
    finally:
        native.set_enabled(True)
    _assert_same(p.predict(scene), off, scene)


def test_the_allow_list_names_every_setting_and_only_them() -> None:
    """A setting GripPPConfig gains is not covered until COVERS says which values are."""
    assert sorted(COVERS) == sorted(f.name for f in fields(GripPPConfig))
    assert not COVERS.get("a_new_switch", _never)(True)


def test_nets_the_lean_path_does_not_cover_take_the_batch_path(scenes):
    scene = scenes["comings and goings"]
    small = {"hidden_channels": 8, "r": 2, "num_seq2seq": 1, "num_blocks": 1}
    # every restricted setting of the allow-list, at a value it does not cover
    restricted = [k for k, ok in COVERS.items() if ok is not _any]
    uncovered = {"rnn": "lstm", "relu_after_graph": True, "heading_input": True,
                 "position_input": True, "eval_mirror": True, "agent_frame": "agent",
                 "decoder_attention_layers": 1}
    assert sorted(restricted) == sorted(uncovered)
    for key, value in uncovered.items():
        net = _net(3, **small, **{key: value})
        assert not COVERS[key](value) and net.for_inference() is None, key
    for kw in ({"rnn": "lstm"}, {"relu_after_graph": True}, {"position_input": True},
               {"agent_types": 5, "position_input": True}, {"eval_mirror": True}):
        p = Predictor(_net(3, **small, **kw), GraphConfig())
        assert p.lean() is None
        _assert_same(p.predict(scene), _batch_path(p).predict(scene), scene)
    cv = Predictor.from_model("constant_velocity", 6, 6)
    assert cv.lean() is None and cv.predict(scene).height == 5 * 6


def test_lean_scene_errors_are_the_batch_paths(scenes):
    scene = scenes["comings and goings"]  # 5 agents at the last frame, 7 in all
    small = {"hidden_channels": 8, "r": 2, "num_seq2seq": 1, "num_blocks": 1}
    capped = Predictor(_net(4, **small), GraphConfig(max_agents=4))
    assert capped.lean() is not None
    with pytest.raises(ValueError, match="has 5 agents to predict but the model takes "
                                         "max_agents=4"):
        capped.predict(scene)
    narrow = Predictor(_net(4, **small, max_agents=6), GraphConfig(max_agents=None))
    assert narrow.lean() is not None
    with pytest.raises(ValueError, match="7 agent slots but the trainable graph holds "
                                         "max_agents=6"):
        narrow.predict(scene)


@pytest.mark.parametrize("norm", ["paper", "authors", "column_per_hop"])
@pytest.mark.parametrize("hops, d_close", [(0, 10.0), (1, 10.0), (2, 6.0), (1, 0.0)])
def test_scene_graph_equals_fixed_adjacency(norm, hops, d_close):
    rng = np.random.default_rng(hops)
    pos = (rng.normal(size=(30, 2)) * 8).astype(np.float32)
    present = rng.random(30) > 0.2
    g = GraphConfig(d_close=d_close, hops=hops, graph_norm=norm)
    ref = fixed_adjacency(torch.from_numpy(pos)[None], torch.from_numpy(present)[None],
                          d_close, hops, norm, g.alpha, real=torch.ones(1, 30, dtype=torch.bool))
    got = scene_graph(pos, present, g)
    assert got.shape == (30, 30, hops + 1) and got.flags.c_contiguous
    np.testing.assert_array_equal(got, ref[0].permute(2, 1, 0).numpy())


def _random_history(rng: np.random.Generator, heading: bool) -> pl.DataFrame:
    rows = []
    for a in rng.choice(1000, size=int(rng.integers(1, 25)), replace=False):
        for f in np.sort(rng.choice(np.arange(100, 110), size=int(rng.integers(1, 10)),
                                    replace=False)):
            rows.append((int(a), int(f), int(rng.integers(1, 6)), float(rng.normal() * 40),
                         float(rng.normal() * 40), float(rng.normal())))
    df = pl.DataFrame(rows, schema=["agent_id", "frame", "agent_type", "x", "y", "heading"],
                      orient="row").sample(fraction=1.0, shuffle=True, seed=int(rng.integers(99)))
    return df if heading else df.drop("heading")


def _arrays_or_error(fn, *args, **kw):
    try:
        return fn(*args, **kw)
    except (HistoryError, pl.exceptions.PolarsError) as e:
        return e


def test_scene_arrays_equals_its_polars_reading(scenes):
    """The numpy reading of the rows is the Polars one (kept for rows with nulls), arrays and
    errors alike, on random scenes and on broken ones."""
    rng = np.random.default_rng(0)
    frames = [_random_history(rng, heading=bool(k % 2)) for k in range(40)]
    frames += [scenes["many agents"], scenes["comings and goings"]]
    base = scenes["comings and goings"]
    frames += [
        pl.concat([base, base.head(1)]),  # an agent twice in one frame
        base.with_columns(pl.when(pl.int_range(pl.len()) == 3).then(9)
                          .otherwise(pl.col("agent_type")).alias("agent_type")),
        base.with_columns(pl.when(pl.int_range(pl.len()) == 1).then(float("inf"))
                          .otherwise(pl.col("y")).alias("y")),
        base.with_columns(pl.col("agent_type").cast(pl.Float64) + 0.5),
        base.with_columns(pl.col("frame") * 2),  # another frame rate
        base.with_columns(pl.col("x").cast(pl.String)),
        base.drop("agent_type"),
    ]
    # an agent whose type changes: the last row's wins
    frames.append(base.with_columns(pl.when(pl.col("frame") == 205).then(2)
                                    .otherwise(pl.col("agent_type")).alias("agent_type")))
    errors = compared = 0
    for df in frames:
        for step in (1, 2):
            d = df.with_columns(pl.col("frame") * step) if step > 1 else df
            got = _arrays_or_error(scene_arrays, d, 12, 6, frame_step=step)
            want = _arrays_or_error(online._scene_arrays_polars, d, 12, 6, 0.5, step,
                                    None)
            compared += 1
            if isinstance(want, Exception):
                errors += 1
                assert type(got) is type(want) and str(got).splitlines()[0] == \
                    str(want).splitlines()[0]
                continue
            for f in ("pos", "valid", "agent_type", "agent_id", "scored", "offsets",
                      "start_frame", "heading"):
                a, b = getattr(got, f), getattr(want, f)
                assert (a is None) == (b is None), f
                if a is not None:
                    assert a.dtype == b.dtype, f
                    np.testing.assert_array_equal(a, b, err_msg=f)
    assert 7 <= errors < compared - 40  # both outcomes were compared


def test_scene_arrays_with_nulls_keeps_the_polars_reading():
    df = pl.DataFrame({"agent_id": [1, 1, 2, 2], "frame": [0, None, 0, 1],
                       "x": [0.0, 1.0, 5.0, 6.0], "y": [0.0] * 4})
    a = scene_arrays(df, 12, 6)  # the row of null frame is dropped, as it always was
    assert a.agent_id.tolist() == [2, 1] and a.valid[:, 4:6].tolist() == [[True, True],
                                                                          [True, False]]


def test_eval_mirror_turned_on_after_a_forecast_leaves_the_lean_path() -> None:
    """The lean path does not mirror: a net whose ``eval_mirror`` is switched on after the
    path's constants were built must answer through the batch path, as a fresh one does."""
    net = _net(4, hidden_channels=16, r=4)
    p = Predictor(net)
    rows = _comings_and_goings()
    assert LeanGripPP.covers(net)
    plain = p.predict(rows)
    assert p._lean is not None  # the constants are cached
    net.eval_mirror = True
    mirrored = p.predict(rows)
    _assert_same(mirrored, _batch_path(p).predict(rows), rows)
    assert not np.allclose(mirrored["x"].to_numpy(), plain["x"].to_numpy(), atol=1e-4)
    net.eval_mirror = False
    _assert_same(p.predict(rows), plain, rows)


def test_batch_size_one_takes_the_one_scene_path(default_net, synthetic_scenes, monkeypatch):
    """``predict_split`` / ``grip predict`` / ``evaluate`` at batch 1 answer through the
    one-scene path, scene by scene, with the batch path's rows and forecasts."""
    test = load_split(synthetic_scenes, "test")
    test = test.select_scenes(np.arange(test.num_scenes) < 12)
    p = Predictor(default_net, GraphConfig())
    calls = []
    real_call = LeanGripPP.__call__
    monkeypatch.setattr(LeanGripPP, "__call__",
                        lambda self, *a, **k: calls.append(1) or real_call(self, *a, **k))
    one = p.predict_split(test, batch_size=1)
    assert len(calls) == test.num_scenes
    ref = _batch_path(p).predict_split(test, batch_size=1)
    many = p.predict_split(test, batch_size=64)
    assert len(calls) == test.num_scenes  # batch 64: the batch path
    for other in (ref, many):
        assert one.drop("x", "y").equals(other.drop("x", "y"))
        for c in ("x", "y"):  # float32 in each scene's frame, as _assert_same allows
            got, want = one[c].to_numpy(), other[c].to_numpy()
            np.testing.assert_allclose(got, want, rtol=0,
                                       atol=max(1e-5, 8 * ULP32 * np.abs(want).max()))


def test_a_history_without_the_columns_the_net_reads_is_one_history_error(scenes):
    """A heading net on rows without `heading`, a size net on rows without `length` /
    `width`: ``HistoryError`` naming the columns, before either path runs."""
    small = {"hidden_channels": 8, "r": 2, "num_seq2seq": 1, "num_blocks": 1}
    for kw, column in (({"heading_input": True}, "heading"), ({"size_input": True}, "width")):
        p = Predictor(_net(4, **small, **kw), GraphConfig())
        with pytest.raises(HistoryError, match=column):
            p.predict(scenes["comings and goings"].drop("length", "width"))
