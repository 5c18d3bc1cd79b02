"""`grip bench`: our figures beside the authors' stored reference, never a ratio to it."""

from __future__ import annotations

import pytest

from grip_lightning.experiments import bench


def test_prepare_bench_table(apollo_raw):
    res = bench.run(["prepare"], raw=str(apollo_raw), repeats=1, threads=1)
    rows = {r["metric"]: r for r in res["rows"]}
    wall = rows["prepare wall (s, median)"]
    assert wall["ours"] > 0 and wall["authors"] == bench.AUTHORS["prepare_seconds"]
    assert 0.5 < rows["prepare output (MB)"]["ours"] < 15
    # a stored figure from another sitting is never divided by today's (speed drifts 2-4x)
    assert all(r["speedup"] is None for r in res["rows"])
    table = bench.format_table(res)
    assert "torch threads: 1" in table and "prepare wall" in table
    head = next(line for line in table.splitlines() if line.startswith("metric"))
    assert head.split() == ["metric", "ours", "authors", "2026-12-14"]  # no ratio column
    assert f"{res['matmul_gflops']} GFLOP/s in this run" in table
    assert "330 GFLOP/s when the authors' code was measured" in table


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


def test_startup_bench_times_whole_processes(apollo_raw):
    res = bench.run(["startup"], raw=str(apollo_raw), repeats=1, threads=1)
    rows = {r["metric"]: r["ours"] for r in res["rows"]}
    assert set(rows) == {"start-up s: grip --help", "start-up s: prepare (up to date)",
                         "start-up s: prepare --force"}
    assert all(v > 0 for v in rows.values())
    assert rows["start-up s: prepare --force"] > rows["start-up s: grip --help"]


def test_help_and_prepare_do_not_import_torch(apollo_raw, tmp_path):
    """The preparation never needs torch (seconds of start-up on this machine): neither
    ``grip --help`` nor a whole ``grip prepare apolloscape`` may import it."""
    import subprocess
    import sys

    code = ("import sys\nfrom grip_lightning.cli.main import main\n"
            "try:\n    main(sys.argv[1:])\nexcept SystemExit:\n    pass\n"
            "print('torch imported:', 'torch' in sys.modules)\n")
    for args in (["--help"], ["prepare", "apolloscape", "--raw", str(apollo_raw), "--out",
                              str(tmp_path), "--quiet"]):
        r = subprocess.run([sys.executable, "-c", code, *args], capture_output=True,
                           text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        assert r.stdout.strip().endswith("torch imported: False"), (args, r.stdout[-300:])
    assert (tmp_path / "apolloscape" / "train.parquet").is_file()


def test_models_bench_is_the_papers_time_table(ngsim_raw_file):
    """CS-LSTM, GRIP and GRIP++ on the same scenes in one run; the ratio (CS-LSTM's time
    over the model's) is computed from this run's own figures."""
    res = bench.run(["models"], raw="", repeats=1, threads=1, ngsim_raw=str(ngsim_raw_file))
    rows = {r["metric"]: r for r in res["rows"]}
    for bs in (1, 128):
        cs = rows[f"NGSIM CS-LSTM s/1000 obj, batch {bs}"]
        assert cs["ours"] > 0 and cs["speedup"] is None
        for name in ("GRIP", "GRIP++"):
            r = rows[f"NGSIM {name} s/1000 obj, batch {bs}"]
            assert r["speedup"] == pytest.approx(cs["ours"] / r["ours"], rel=0.05, abs=0.06)
    assert "ratio" in bench.format_table(res).splitlines()[4]
