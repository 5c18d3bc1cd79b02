"""The fixed graph: hop structure, normalisation by hand, padding and absent agents."""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import pytest
import torch

from grip_lightning.data.graph import fixed_adjacency, hop_distance


def _one(points, present=None, real=None, **kw):
    pos = torch.tensor([points], dtype=torch.float32)
    n = pos.shape[1]
    pres = torch.ones(1, n, dtype=torch.bool) if present is None else torch.tensor([present])
    re = None if real is None else torch.tensor([real])
    return fixed_adjacency(pos, pres, real=re, **kw)[0]


def test_two_neighbours_paper_norm_by_hand():
    # 0 and 1 are 5 m apart, 2 is 15 m from 1: only the 0-1 edge at 10 m
    g = _one([[0, 0], [5, 0], [20, 0]], d_close=10.0, hops=1, norm="paper", alpha=0.001)
    assert g.shape == (2, 3, 3)
    a = 0.001
    # A0 = I: Λ = 1 + α on each row
    np.testing.assert_allclose(g[0].numpy(), np.eye(3) / (1 + a), rtol=1e-6)
    # A1: degrees 1, 1, 0 -> G = 1/sqrt((1+a)(1+a)) on the edge, 0 elsewhere
    want = np.zeros((3, 3))
    want[0, 1] = want[1, 0] = 1 / (1 + a)
    np.testing.assert_allclose(g[1].numpy(), want, rtol=1e-6)


def test_self_loops_only_in_a0_and_symmetric():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 30, size=(12, 2))
    g = _one(pts.tolist(), d_close=8.0, hops=2)
    for k in range(3):
        np.testing.assert_allclose(g[k].numpy(), g[k].numpy().T, atol=1e-7)
    assert np.all(np.diag(g[1].numpy()) == 0) and np.all(np.diag(g[2].numpy()) == 0)
    assert np.all(np.diag(g[0].numpy()) > 0)


def test_two_hops_chain():
    # chain 0 - 1 - 2 with 8 m links at D_close 10: A2 holds 0-2 only
    g = _one([[0, 0], [8, 0], [16, 0]], d_close=10.0, hops=2, norm="paper", alpha=0.0)
    a2 = (g[2] > 0).numpy()
    assert a2[0, 2] and a2[2, 0] and a2.sum() == 2
    a1 = (g[1] > 0).numpy()
    assert a1[0, 1] and a1[1, 2] and not a1[0, 2]
    # degrees in A1: 1, 2, 1 -> G1[0,1] = 1/sqrt(1*2)
    assert math.isclose(float(g[1][0, 1]), 1 / math.sqrt(2), rel_tol=1e-6)


def test_column_norm_by_hand():
    g = _one([[0, 0], [8, 0], [16, 0]], d_close=10.0, hops=1, norm="column")
    a1 = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], dtype=float)
    col = a1.sum(0)
    np.testing.assert_allclose(g[1].numpy(), a1 / col[None, :], rtol=1e-6)
    np.testing.assert_allclose(g[0].numpy(), np.eye(3), rtol=1e-6)


def test_column_per_hop_is_the_old_column() -> None:
    pts = [[0, 0], [8, 0], [16, 0], [30, 0]]
    torch.testing.assert_close(_one(pts, d_close=10.0, hops=2, norm="column_per_hop"),
                               _one(pts, d_close=10.0, hops=2, norm="column"))


def test_authors_norm_by_hand():
    """The authors' rule: one column-degree normalisation of I + A1 + A2, then split per
    hop (so each column sums to 1 over all hops together, not per hop)."""
    g = _one([[0, 0], [8, 0], [16, 0]], d_close=10.0, hops=2, norm="authors").numpy()
    a0 = np.eye(3)
    a1 = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], dtype=float)
    a2 = np.array([[0, 0, 1], [0, 0, 0], [1, 0, 0]], dtype=float)
    col = (a0 + a1 + a2).sum(0)  # 3, 2, 3
    for k, a in enumerate((a0, a1, a2)):
        np.testing.assert_allclose(g[k], a / col[None, :], rtol=1e-6)
    np.testing.assert_allclose(g.sum(axis=(0, 1)), np.ones(3), rtol=1e-6)
    per_hop = _one([[0, 0], [8, 0], [16, 0]], d_close=10.0, hops=2, norm="column_per_hop")
    assert not np.allclose(per_hop.numpy(), g)  # a different rule


def test_d_close_zero_means_no_neighbours():
    g = _one([[0, 0], [0.1, 0], [0.2, 0]], d_close=0.0, hops=2)
    assert torch.count_nonzero(g[1:]) == 0
    assert torch.count_nonzero(g[0]) == 3


def test_one_agent():
    g = _one([[3.0, 4.0]], d_close=10.0, hops=2)
    assert g.shape == (3, 1, 1)
    assert float(g[0, 0, 0]) == pytest.approx(1 / 1.001)
    assert float(g[1:].abs().sum()) == 0


def test_absent_agent_keeps_self_edge_but_no_neighbours_and_padding_gets_nothing():
    # slot 1 is a real agent absent at the last observed step; slot 2 is padding
    g = _one(
        [[0, 0], [1, 0], [2, 0]], present=[True, False, False], real=[True, True, False],
        d_close=10.0, hops=1,
    )
    assert float(g[0, 1, 1]) > 0 and float(g[0, 2, 2]) == 0
    assert float(g[1].abs().sum()) == 0
    assert float(g[:, 2].abs().sum()) == 0 and float(g[:, :, 2].abs().sum()) == 0


def _bfs_hops(pts: np.ndarray, d: float, hops: int) -> np.ndarray:
    n = len(pts)
    adj = [[j for j in range(n) if j != i and np.hypot(*(pts[i] - pts[j])) < d] for i in range(n)]
    out = np.full((n, n), hops + 1)
    for s in range(n):
        out[s, s] = 0
        q = deque([s])
        while q:
            u = q.popleft()
            for v in adj[u]:
                if out[s, v] > out[s, u] + 1 and out[s, u] + 1 <= hops:
                    out[s, v] = out[s, u] + 1
                    q.append(v)
    return out


@pytest.mark.parametrize("n", [2, 30, 80])
def test_hops_match_bfs_many_agents(n):
    rng = np.random.default_rng(n)
    pts = rng.uniform(0, 60, size=(n, 2))
    got = hop_distance(
        torch.tensor(pts[None], dtype=torch.float32), torch.ones(1, n, dtype=torch.bool), 9.0, 3
    )[0].numpy()
    np.testing.assert_array_equal(got, _bfs_hops(pts.astype(np.float32).astype(float), 9.0, 3))


def test_batch_padding_does_not_change_a_scene_graph():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 20, size=(5, 2))
    alone = _one(pts.tolist(), d_close=7.0, hops=2)
    padded = np.concatenate([pts, rng.uniform(0, 20, size=(4, 2))])
    real = [True] * 5 + [False] * 4
    g = _one(padded.tolist(), present=real, real=real, d_close=7.0, hops=2)
    np.testing.assert_allclose(g[:, :5, :5].numpy(), alone.numpy(), atol=1e-7)
    assert float(g[:, 5:].abs().sum() + g[:, :, 5:].abs().sum()) == 0


def test_bad_arguments():
    with pytest.raises(ValueError, match="hops"):
        _one([[0, 0]], d_close=1.0, hops=-1)
    with pytest.raises(ValueError, match="norm"):
        _one([[0, 0]], d_close=1.0, norm="rows")


def test_collated_synthetic_scenes_match_bfs(synthetic_scenes):
    """Every scene of a collated batch (one agent to > 60, agents absent at the last
    observed step, padding): hops by BFS over the present agents, self edge only for the
    absent ones, nothing for padded slots."""
    from grip_lightning.data import SceneCollator, load_split
    from grip_lightning.data.graph import GraphConfig

    arrays = load_split(synthetic_scenes, "val").with_history_only()
    hops = 2
    b = SceneCollator(arrays, GraphConfig(d_close=10.0, hops=hops))(range(arrays.num_scenes))
    h = b.history
    linked = (b.adjacency > 0).numpy()  # (B, K, N, N)
    assert linked[:, 2].any()  # some two-hop pairs
    for k, n in enumerate(arrays.sizes):
        present = b.valid[k, :n, h - 1].numpy()
        pts = b.pos[k, :n, h - 1].numpy()[present].astype(float)
        want = _bfs_hops(pts, 10.0, hops)
        for j in range(hops + 1):
            np.testing.assert_array_equal(linked[k, j][:n, :n][np.ix_(present, present)],
                                          want == j)
        absent = ~present
        assert linked[k, 0][:n, :n].diagonal().all()
        assert not linked[k, 1:, :n, :n][:, absent].any()
        assert not linked[k, 1:, :n, :n][:, :, absent].any()
        assert not linked[k, :, n:].any() and not linked[k, :, :, n:].any()
