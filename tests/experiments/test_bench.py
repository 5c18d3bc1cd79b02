"""`grip bench`: the table has our figure beside the authors' and a consistent ratio."""

from __future__ import annotations

import pytest

from grip_lightning.experiments import bench


def test_prepare_bench_table(apollo_raw):
    res = bench.run(["prepare"], raw=str(apollo_raw), repeats=1, threads=1)
    rows = {r["metric"]: r for r in res["rows"]}
    wall = rows["prepare wall (s, median)"]
    assert wall["ours"] > 0 and wall["speedup"] == pytest.approx(15.4 / wall["ours"], rel=0.05)
    assert 0.5 < rows["prepare output (MB)"]["ours"] < 15
    table = bench.format_table(res)
    assert "torch threads: 1" in table and "prepare wall" in table


def test_unknown_part_is_refused(apollo_raw):
    with pytest.raises(SystemExit, match="unknown part"):
        bench.run(["nope"], raw=str(apollo_raw))


def test_train_bench_times_make_trains_loss():
    """The throughput figure is for the loss ``make train`` trains with (it decides which
    predictions a step makes), so the two must not drift apart."""
    from pathlib import Path

    import yaml

    config = Path(__file__).parents[2] / "configs" / "apolloscape_grip_pp.yaml"
    assert yaml.safe_load(config.read_text())["model"]["loss"] == bench.TRAIN_LOSS
