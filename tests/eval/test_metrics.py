"""Metrics against direct, independent numpy computations of the official rules."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from grip_lightning.data.batch import SceneBatch
from grip_lightning.eval.metrics import (
    ADEFDE,
    CLASS_WEIGHTS,
    METRIC_KEYS,
    ApolloMetrics,
    ApolloStats,
    RMSEPerStep,
    agent_class,
    apollo_stats,
    combine,
)

#: a real recording under ../shared/data, beside the repository (as tests/conftest.py)
APOLLO_FILE = (Path(__file__).resolve().parents[2].parent / "shared" / "data" / "apolloscape"
               / "prediction_train" / "result_9048_1_frame.txt")
TYPE_TO_CLASS = {1: "vehicle", 2: "vehicle", 3: "pedestrian", 4: "bicycle"}


# ---------------------------------------------------------------- independent reference
def reference_apollo(pred, target, valid, scored, agent_type, missing=None, empty="zero"):
    """The official rule the plain way: collect every error of a class in a list, take the mean."""
    ade = {"vehicle": [], "pedestrian": [], "bicycle": []}
    fde = {"vehicle": [], "pedestrian": [], "bicycle": []}
    b_, n_, tf = valid.shape
    for b in range(b_):
        for n in range(n_):
            t = int(agent_type[b, n])
            if not scored[b, n] or t not in TYPE_TO_CLASS:
                continue
            c = TYPE_TO_CLASS[t]
            for s in range(tf):
                if not valid[b, n, s]:
                    continue
                if missing is not None and missing[b, n]:
                    e = 100.0
                else:
                    dx = float(pred[b, n, s, 0]) - float(target[b, n, s, 0])
                    dy = float(pred[b, n, s, 1]) - float(target[b, n, s, 1])
                    e = math.sqrt(dx * dx + dy * dy)
                ade[c].append(e)
                if s == tf - 1:
                    fde[c].append(e)
    return reference_combine(ade, fde, empty)


def reference_combine(ade, fde, empty="zero"):
    out = {}
    for kind, lists in (("ade", ade), ("fde", fde)):
        ws, present = 0.0, 0
        for c, w in zip(("vehicle", "pedestrian", "bicycle"), CLASS_WEIGHTS, strict=True):
            m = float(np.mean(lists[c])) if lists[c] else float("nan")
            out[f"{kind}_{c}"] = m
            if lists[c]:
                ws += w * m
                present += 1
        if present == 0 or (empty == "nan" and present < 3):
            ws = float("nan")
        out[f"ws{kind}"] = ws
    return out


def assert_same(got: dict, want: dict) -> None:
    assert set(got) == set(METRIC_KEYS) == set(want)
    for k in METRIC_KEYS:
        g = float(got[k])
        if math.isnan(want[k]):
            assert math.isnan(g), (k, g)
        else:
            assert g == pytest.approx(want[k], rel=1e-9, abs=1e-9), k


def random_scene(seed: int, b=5, n=9, tf=6, types=(0, 1, 2, 3, 4, 5), pad_scene=True):
    """Random padded batch: padding (type 0), type 5, unscored agents, random GT gaps.

    Predictions in padded/unscored slots are NaN to prove they cannot leak into the sums.
    """
    g = np.random.default_rng(seed)
    agent_type = g.choice(types, size=(b, n))
    if pad_scene:
        agent_type[0] = 0  # a scene with zero real agents
    real = agent_type > 0
    scored = real & (g.random((b, n)) < 0.7)
    valid = real[..., None] & (g.random((b, n, tf)) < 0.75)
    target = g.normal(0, 20, size=(b, n, tf, 2))
    pred = target + g.normal(0, 2, size=(b, n, tf, 2))
    target[~valid] = 0.0
    pred[~scored] = np.nan
    t = {
        "pred": torch.tensor(pred, dtype=torch.float32),
        "target": torch.tensor(target, dtype=torch.float32),
        "valid": torch.tensor(valid),
        "scored": torch.tensor(scored),
        "agent_type": torch.tensor(agent_type, dtype=torch.long),
    }
    # reference sees exactly the same float32 values
    a = {k: v.numpy() for k, v in t.items()}
    return t, a


# ---------------------------------------------------------------- ApolloScape rule
def test_agent_class_mapping() -> None:
    got = agent_class(torch.tensor([0, 1, 2, 3, 4, 5, -1, 7])).tolist()
    assert got == [-1, 0, 0, 1, 2, -1, -1, -1]


@pytest.mark.parametrize("seed", range(6))
def test_matches_reference_random(seed: int) -> None:
    t, a = random_scene(seed)
    m = ApolloMetrics()
    m.update(**t)
    assert_same(m.compute(), reference_apollo(**a))
    # the pure path gives the same thing
    assert_same(combine(apollo_stats(**t)), reference_apollo(**a))


def test_empty_class_behaviour() -> None:
    t, a = random_scene(11, types=(0, 1, 2, 3, 5))  # no bicycles
    m = ApolloMetrics()
    m.update(**t)
    out = m.compute()
    assert math.isnan(float(out["ade_bicycle"])) and math.isnan(float(out["fde_bicycle"]))
    assert float(out["wsade"]) == pytest.approx(
        0.20 * float(out["ade_vehicle"]) + 0.58 * float(out["ade_pedestrian"]), rel=1e-12
    )
    assert_same(out, reference_apollo(**a))
    strict = ApolloMetrics(empty_class="nan")
    strict.update(**t)
    s = strict.compute()
    assert math.isnan(float(s["wsade"])) and math.isnan(float(s["wsfde"]))
    assert float(s["ade_vehicle"]) == float(out["ade_vehicle"])
    with pytest.raises(ValueError):
        ApolloMetrics(empty_class="renormalise")  # type: ignore[arg-type]


def test_fully_padded_batch_and_no_updates() -> None:
    t, _ = random_scene(3, types=(0,))
    m = ApolloMetrics()
    m.update(**t)
    out = m.compute()
    assert all(math.isnan(float(out[k])) for k in METRIC_KEYS)
    # padded scenes alongside real ones change nothing
    t1, a1 = random_scene(4, pad_scene=False)
    m1, m2 = ApolloMetrics(), ApolloMetrics()
    m1.update(**t1)
    m2.update(**{k: torch.cat([t[k], t1[k]]) for k in t})
    assert_same(m1.compute(), reference_apollo(**a1))
    for k in METRIC_KEYS:
        torch.testing.assert_close(m1.compute()[k], m2.compute()[k], equal_nan=True)


def test_unscored_and_type5_ignored() -> None:
    t, _ = random_scene(5)
    base = ApolloMetrics()
    base.update(**t)
    # wreck every unscored / type-5 / padded prediction: nothing may change
    t2 = dict(t)
    ignore = ~t["scored"] | (t["agent_type"] == 5) | (t["agent_type"] == 0)
    t2["pred"] = torch.where(ignore[..., None, None], torch.full_like(t["pred"], 1e6), t["pred"])
    m = ApolloMetrics()
    m.update(**t2)
    for k in METRIC_KEYS:
        torch.testing.assert_close(base.compute()[k], m.compute()[k], equal_nan=True)


def test_fde_skips_object_without_last_step() -> None:
    tf = 6
    target = torch.zeros(1, 2, tf, 2)
    pred = torch.zeros(1, 2, tf, 2)
    pred[0, 0, :, 0] = torch.arange(1.0, tf + 1)  # vehicle 0: error t+1 at step t
    pred[0, 1, :, 1] = 10.0  # vehicle 1: error 10 everywhere
    valid = torch.ones(1, 2, tf, dtype=torch.bool)
    valid[0, 0, -1] = False  # vehicle 0 has no GT at the last step
    valid[0, 1, 0] = False
    scored = torch.ones(1, 2, dtype=torch.bool)
    types = torch.tensor([[1, 2]])
    out = combine(apollo_stats(pred, target, valid, scored, types))
    assert float(out["ade_vehicle"]) == pytest.approx((1 + 2 + 3 + 4 + 5 + 10 * 5) / 10)
    assert float(out["fde_vehicle"]) == pytest.approx(10.0)  # only vehicle 1 counts
    assert float(out["wsfde"]) == pytest.approx(0.20 * 10.0)
    # only vehicle 0, which lacks the last step: FDE undefined
    only0 = combine(
        apollo_stats(pred[:, :1], target[:, :1], valid[:, :1], scored[:, :1], types[:, :1])
    )
    assert math.isnan(float(only0["fde_vehicle"])) and math.isnan(float(only0["wsfde"]))
    assert float(only0["ade_vehicle"]) == pytest.approx(3.0)


def test_batching_invariance() -> None:
    t, a = random_scene(21, b=10)
    one = ApolloMetrics()
    one.update(**t)
    chunked = ApolloMetrics()
    for idx in (slice(0, 3), slice(3, 4), slice(4, 10)):
        chunked.update(**{k: v[idx] for k, v in t.items()})
    for k in METRIC_KEYS:
        torch.testing.assert_close(one.compute()[k], chunked.compute()[k], equal_nan=True)
    assert_same(chunked.compute(), reference_apollo(**a))
    # ApolloStats are additive too (file-based path)
    st = apollo_stats(**{k: v[:4] for k, v in t.items()}) + apollo_stats(
        **{k: v[4:] for k, v in t.items()}
    )
    assert_same(combine(st), reference_apollo(**a))
    assert_same(combine(ApolloStats.zeros() + st), reference_apollo(**a))


def test_missing_penalty() -> None:
    t, a = random_scene(8)
    g = np.random.default_rng(0)
    missing = torch.tensor(g.random(t["scored"].shape) < 0.3)  # also hits unscored: ignored
    m = ApolloMetrics()
    m.update(**t, missing=missing)
    assert_same(m.compute(), reference_apollo(**a, missing=missing.numpy()))
    # a single missing pedestrian with 4 valid steps: 100 m each, final step included
    pred = torch.full((1, 1, 6, 2), float("nan"))
    valid = torch.tensor([[[True, False, True, True, False, True]]])
    st = apollo_stats(
        pred,
        torch.zeros(1, 1, 6, 2),
        valid,
        torch.ones(1, 1, dtype=torch.bool),
        torch.tensor([[3]]),
        missing=torch.ones(1, 1, dtype=torch.bool),
    )
    assert st.ade_sum.tolist() == [0.0, 400.0, 0.0] and st.ade_count.tolist() == [0.0, 4.0, 0.0]
    assert st.fde_sum.tolist() == [0.0, 100.0, 0.0] and st.fde_count.tolist() == [0.0, 1.0, 0.0]
    out = combine(st)
    assert float(out["wsade"]) == pytest.approx(0.58 * 100.0)



@pytest.mark.parametrize("per_step", [False, True])
@pytest.mark.parametrize("seed", [0, 1])
def test_numpy_and_torch_paths_give_the_same_figures(seed: int, per_step: bool) -> None:
    """``grip evaluate --pred`` runs the rule on numpy arrays, the metrics on tensors: the
    same figures (headline and per step) to 1e-9, and both the plain computation here.
    Missing objects (whole, or at some steps), objects without any ground truth, padding,
    type 5 and all three classes are in the data."""
    from grip_lightning.eval.metrics import ClassErrorPerStep
    from grip_lightning.eval.rule import apollo_stats as np_stats
    from grip_lightning.eval.rule import combine as np_combine
    from grip_lightning.eval.rule import step_stats

    g = np.random.default_rng(seed)
    b, n, tf = 3, 40, 6
    types = g.integers(0, 6, (b, n))
    types[0, :5] = [1, 2, 3, 4, 5]
    scored = (types > 0) & (g.random((b, n)) < 0.8)
    valid = g.random((b, n, tf)) < 0.7
    valid[:, 5:9] = False  # scored objects with no ground truth at all
    scored[:, 5:9] = True
    target = g.normal(0, 20, (b, n, tf, 2))
    pred = target + g.normal(0, 3, (b, n, tf, 2))
    pred[~valid] = np.nan  # never read
    missing = g.random((b, n, tf) if per_step else (b, n)) < 0.2

    # the independent figure: every error of a class in a list, per step
    errs = {(c, s): [] for c in TYPE_TO_CLASS.values() for s in range(tf)}
    for i, j, s in zip(*np.nonzero(valid), strict=True):
        if not scored[i, j] or int(types[i, j]) not in TYPE_TO_CLASS:
            continue
        gone = missing[i, j, s] if per_step else missing[i, j]
        e = 100.0 if gone else math.dist(pred[i, j, s], target[i, j, s])
        errs[TYPE_TO_CLASS[int(types[i, j])], s].append(e)
    classes = ("vehicle", "pedestrian", "bicycle")
    want = {f"ade_{c}": float(np.mean(sum((errs[c, s] for s in range(tf)), []))) for c in classes}
    want |= {f"fde_{c}": float(np.mean(errs[c, tf - 1])) for c in classes}
    for kind in ("ade", "fde"):
        want[f"ws{kind}"] = sum(w * want[f"{kind}_{c}"]
                                for c, w in zip(classes, CLASS_WEIGHTS, strict=True))
    want_steps = np.array([[np.mean(errs[c, s]) for c in classes] for s in range(tf)])
    assert any(100.0 in v for v in errs.values()), "no missing object was scored"

    args = (pred, target, valid, scored, types, missing)
    got_np = np_combine(np_stats(*args))
    steps_np = np.array([[float(np_combine(st)[f"ade_{c}"]) for c in classes]
                         for st in step_stats(*args)])
    tensors = [torch.from_numpy(np.ascontiguousarray(x)) for x in args]
    m, per = ApolloMetrics(), ClassErrorPerStep(tf)
    m.update(*tensors)
    per.update(*tensors)
    got_torch = m.compute()
    assert all(isinstance(v, torch.Tensor) for v in got_torch.values())
    assert not any(isinstance(v, torch.Tensor) for v in got_np.values())
    assert_same(got_np, want)
    assert_same(got_torch, want)
    for k in METRIC_KEYS:
        assert abs(float(got_np[k]) - float(got_torch[k])) <= 1e-9, k
    np.testing.assert_allclose(steps_np, want_steps, rtol=0, atol=1e-9)
    np.testing.assert_allclose(per.compute().numpy(), steps_np, rtol=0, atol=1e-9)

def test_ddp_like_merge() -> None:
    t, a = random_scene(33, b=8)
    whole = ApolloMetrics()
    whole.update(**t)
    r0, r1 = ApolloMetrics(), ApolloMetrics()
    r0.update(**{k: v[:5] for k, v in t.items()})
    r1.update(**{k: v[5:] for k, v in t.items()})
    # manual "all-reduce sum" of the states
    manual = ApolloMetrics()
    manual.update(**{k: v[:0] for k, v in t.items()})  # an empty update: states stay 0
    for name in ("ade_sum", "ade_count", "fde_sum", "fde_count"):
        assert getattr(r0, name).dtype == torch.float64
        setattr(manual, name, getattr(r0, name) + getattr(r1, name))
    # torchmetrics' own merge
    r0.merge_state(r1)
    for other in (manual, r0):
        for k in METRIC_KEYS:
            torch.testing.assert_close(whole.compute()[k], other.compute()[k], equal_nan=True)
    assert_same(r0.compute(), reference_apollo(**a))
    assert all(r0._reductions[n] is not None for n in ("ade_sum", "fde_count"))


# ---------------------------------------------------------------- real ApolloScape rows
def _load_window() -> dict[int, dict[int, tuple[int, float, float]]]:
    rows = np.loadtxt(APOLLO_FILE, max_rows=2000)
    frames: dict[int, dict[int, tuple[int, float, float]]] = {}
    for r in rows:
        f = int(r[0])
        if f <= 11:
            frames.setdefault(f, {})[int(r[1])] = (int(r[2]), float(r[3]), float(r[4]))
    assert sorted(frames) == list(range(12)), "expected consecutive frames 0..11"
    return frames


@pytest.mark.real_data
@pytest.mark.skipif(not APOLLO_FILE.exists(), reason="ApolloScape data not present")
def test_real_data_constant_velocity() -> None:
    frames = _load_window()
    hist, fut = 6, 6
    last = hist - 1
    ids = sorted({i for f in range(12) for i in frames[f]})
    n = len(ids)

    # direct computation straight from the rows (dicts, no padded tensors)
    def cv_pred(oid: int, k: int) -> tuple[float, float]:
        _, x5, y5 = frames[last][oid]
        if oid in frames[last - 1]:
            _, x4, y4 = frames[last - 1][oid]
            vx, vy = x5 - x4, y5 - y4
        else:
            vx = vy = 0.0
        return x5 + (k + 1) * vx, y5 + (k + 1) * vy

    ade = {"vehicle": [], "pedestrian": [], "bicycle": []}
    fde = {"vehicle": [], "pedestrian": [], "bicycle": []}
    for oid, (typ, _, _) in frames[last].items():
        if typ not in TYPE_TO_CLASS:
            continue
        for k in range(fut):
            row = frames[hist + k].get(oid)
            if row is None:
                continue
            px, py = cv_pred(oid, k)
            e = math.hypot(px - row[1], py - row[2])
            ade[TYPE_TO_CLASS[typ]].append(e)
            if k == fut - 1:
                fde[TYPE_TO_CLASS[typ]].append(e)
    want = reference_combine(ade, fde)
    assert sum(map(len, ade.values())) > 10

    # the same window as a padded SceneBatch (one scene + one fully padded scene)
    npad = n + 3
    pos = torch.zeros(2, npad, 12, 2, dtype=torch.float64)
    valid = torch.zeros(2, npad, 12, dtype=torch.bool)
    agent_type = torch.zeros(2, npad, dtype=torch.long)
    for j, oid in enumerate(ids):
        for f in range(12):
            if oid in frames[f]:
                typ, x, y = frames[f][oid]
                pos[0, j, f] = torch.tensor([x, y], dtype=torch.float64)
                valid[0, j, f] = True
                agent_type[0, j] = typ
    origin = pos[0, :, last][valid[0, :, last]].mean(0)
    pos[0] = torch.where(valid[0][..., None], pos[0] - origin, 0.0)
    scored = valid[:, :, last].clone()
    batch = SceneBatch(
        pos=pos.float(),
        valid=valid,
        agent_mask=agent_type > 0,
        scored=scored,
        agent_type=agent_type,
        agent_id=torch.full((2, npad), -1),
        adjacency=torch.zeros(2, 1, npad, npad),
        origin=torch.stack([origin, torch.zeros(2, dtype=torch.float64)]),
        rotation=torch.zeros(2),
        scene_id=torch.arange(2),
        history=hist,
    )
    p5, p4 = batch.pos[:, :, last], batch.pos[:, :, last - 1]
    vel = torch.where(batch.valid[:, :, last - 1, None], p5 - p4, 0.0)
    steps = torch.arange(1, fut + 1, dtype=torch.float32)[None, None, :, None]
    pred = p5[:, :, None] + steps * vel[:, :, None]

    m = ApolloMetrics()
    m.update_from_batch(pred, batch)
    got = m.compute()
    for k in METRIC_KEYS:  # float32 scene-frame positions: sub-millimetre agreement
        if math.isnan(want[k]):
            assert math.isnan(float(got[k]))
        else:
            assert float(got[k]) == pytest.approx(want[k], abs=1e-4), k
    # the generic update on world-frame float64 agrees exactly with the reference
    world_pred = batch.to_world(pred)
    m2 = ApolloMetrics()
    m2.update(
        world_pred, batch.to_world(batch.fut_pos), batch.fut_valid, batch.scored, batch.agent_type
    )
    for k in METRIC_KEYS:
        if not math.isnan(want[k]):
            assert float(m2.compute()[k]) == pytest.approx(want[k], abs=1e-4), k


# ---------------------------------------------------------------- synthetic prepared scenes
@pytest.mark.parametrize("rotate_p", [0.0, 1.0])
def test_collated_synthetic_scenes_constant_velocity(synthetic_scenes, rotate_p) -> None:
    """Synthetic prepared scenes through the collator (padding to > 60 slots, a one-agent
    scene, future-only and vanishing agents, type 5, random rotations): the metrics of a
    constant-velocity prediction equal the reference computed per agent, in world metres,
    straight from the unpadded split arrays."""
    from grip_lightning.data import SceneCollator, load_split

    a = load_split(synthetic_scenes, "val")
    h, last = a.history, a.history - 1
    batch = SceneCollator(a, rotate_p=rotate_p)(range(a.num_scenes), seed=5)
    assert bool((batch.rotation != 0).all()) == (rotate_p == 1.0)
    p5, p4 = batch.pos[:, :, last], batch.pos[:, :, last - 1]
    vel = torch.where(batch.valid[:, :, last - 1, None], p5 - p4, 0.0)
    steps = torch.arange(1, batch.future + 1, dtype=torch.float32)[None, None, :, None]
    m = ApolloMetrics()
    m.update_from_batch(p5[:, :, None] + steps * vel[:, :, None], batch)

    # reference: every stored agent as its own one-agent "scene", world float64
    pos = a.pos.astype(np.float64)
    v_world = np.where(a.valid[:, last - 1, None], pos[:, last] - pos[:, last - 1], 0.0)
    pred = pos[:, last, None] + np.arange(1, a.steps - h + 1)[None, :, None] * v_world[:, None]
    want = reference_apollo(pred[:, None], pos[:, None, h:], a.valid[:, None, h:],
                            a.scored[:, None], a.agent_type[:, None])
    got = m.compute()
    assert all(not math.isnan(want[k]) for k in METRIC_KEYS)
    for k in METRIC_KEYS:  # float32 scene-frame positions: sub-millimetre agreement
        assert float(got[k]) == pytest.approx(want[k], abs=1e-4), k


# ---------------------------------------------------------------- RMSE and plain ADE/FDE
def test_rmse_per_step_matches_numpy() -> None:
    t, a = random_scene(13, tf=25)
    mask = a["valid"] & a["scored"][..., None]
    want = []
    for s in range(25):
        sq = [
            float(np.sum((a["pred"][b, n, s].astype(np.float64) - a["target"][b, n, s]) ** 2))
            for b in range(mask.shape[0])
            for n in range(mask.shape[1])
            if mask[b, n, s]
        ]
        want.append(math.sqrt(sum(sq) / len(sq)) if sq else float("nan"))
    m = RMSEPerStep(num_steps=25)
    m.update(t["pred"][:2], t["target"][:2], torch.tensor(mask[:2]))
    m.update(t["pred"][2:], t["target"][2:], torch.tensor(mask[2:]))
    got = m.compute()
    assert got.shape == (25,)
    np.testing.assert_allclose(got.numpy(), np.array(want), rtol=1e-9)
    # a step nobody has is nan
    m0 = RMSEPerStep(num_steps=25)
    m0.update(t["pred"], t["target"], torch.zeros_like(t["valid"]))
    assert torch.isnan(m0.compute()).all()
    with pytest.raises(ValueError):
        RMSEPerStep(num_steps=24).update(t["pred"], t["target"], torch.tensor(mask))


def test_adefde_matches_numpy() -> None:
    t, a = random_scene(17)
    mask = a["valid"] & a["scored"][..., None]
    errs, finals = [], []
    for b, n, s in zip(*np.nonzero(mask), strict=True):
        e = float(np.linalg.norm(a["pred"][b, n, s].astype(np.float64) - a["target"][b, n, s]))
        errs.append(e)
        if s == mask.shape[2] - 1:
            finals.append(e)
    m = ADEFDE()
    m.update(t["pred"], t["target"], torch.tensor(mask))
    out = m.compute()
    assert float(out["ade"]) == pytest.approx(np.mean(errs), rel=1e-9)
    assert float(out["fde"]) == pytest.approx(np.mean(finals), rel=1e-9)
    empty = ADEFDE()
    empty.update(t["pred"], t["target"], torch.zeros_like(t["valid"]))
    assert math.isnan(float(empty.compute()["ade"])) and math.isnan(float(empty.compute()["fde"]))


def test_update_from_batch_rmse_adefde() -> None:
    t, a = random_scene(19)
    b, n, tf = t["valid"].shape
    hist = 4
    pos = torch.cat([torch.zeros(b, n, hist, 2), torch.nan_to_num(t["target"])], dim=2)
    valid = torch.cat([torch.ones(b, n, hist, dtype=torch.bool), t["valid"]], dim=2)
    batch = SceneBatch(
        pos=pos,
        valid=valid,
        agent_mask=t["agent_type"] > 0,
        scored=t["scored"],
        agent_type=t["agent_type"],
        agent_id=torch.zeros(b, n, dtype=torch.long),
        adjacency=torch.zeros(b, 1, n, n),
        origin=torch.zeros(b, 2, dtype=torch.float64),
        rotation=torch.zeros(b),
        scene_id=torch.arange(b),
        history=hist,
    )
    mask = t["valid"] & t["scored"][..., None]
    r1, r2 = RMSEPerStep(tf), RMSEPerStep(tf)
    r1.update_from_batch(t["pred"], batch)
    r2.update(t["pred"], t["target"], mask)
    torch.testing.assert_close(r1.compute(), r2.compute(), equal_nan=True)
    d1, d2 = ADEFDE(), ADEFDE()
    d1.update_from_batch(t["pred"], batch)
    d2.update(t["pred"], t["target"], mask)
    assert d1.compute() == d2.compute()
    # all real agents instead of scored ones (finite preds needed there)
    d3 = ADEFDE()
    d3.update_from_batch(torch.nan_to_num(t["pred"]), batch, scored_only=False)
    assert int(d3.fde_count) == int((t["valid"][..., -1] & (t["agent_type"] > 0)).sum())
    m1 = ApolloMetrics()
    m1.update_from_batch(t["pred"], batch)
    assert_same(m1.compute(), reference_apollo(**a))


def test_update_from_batch_resets_compute_cache() -> None:
    t, _ = random_scene(23, b=6)
    b, n, _ = t["valid"].shape
    batch = SceneBatch(
        pos=torch.cat([torch.zeros(b, n, 2, 2), t["target"]], dim=2),
        valid=torch.cat([torch.ones(b, n, 2, dtype=torch.bool), t["valid"]], dim=2),
        agent_mask=t["agent_type"] > 0,
        scored=t["scored"],
        agent_type=t["agent_type"],
        agent_id=torch.zeros(b, n, dtype=torch.long),
        adjacency=torch.zeros(b, 1, n, n),
        origin=torch.zeros(b, 2, dtype=torch.float64),
        rotation=torch.zeros(b),
        scene_id=torch.arange(b),
        history=2,
    )
    m = ApolloMetrics()
    m.update_from_batch(t["pred"], batch)
    first = float(m.compute()["ade_vehicle"])
    m.update_from_batch(t["pred"] + 50.0, batch)
    assert float(m.compute()["ade_vehicle"]) > first + 1.0
    m.reset()
    assert float(m.ade_count.sum()) == 0.0


def test_states_stay_float64_under_module_dtype_casts() -> None:
    t, a = random_scene(29)
    for m in (ApolloMetrics(), RMSEPerStep(6), ADEFDE()):
        m.to(torch.bfloat16)
        m.half()
        m.to(dtype=torch.float32)
        assert all(getattr(m, k).dtype == torch.float64 for k in m._defaults)
    m = ApolloMetrics()
    m.update(**t)
    m.to(torch.bfloat16)
    assert_same(m.compute(), reference_apollo(**a))
