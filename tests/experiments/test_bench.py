"""`grip bench`: our figures beside the authors' stored reference, never a ratio to it."""

from __future__ import annotations

import re

import pytest

from grip_lightning.experiments import bench
from grip_lightning.models.fast import native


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
    with pytest.raises(bench.BenchError, match=r"^part: 'nope': expected one of startup, "):
        bench.run(["nope"], raw=str(apollo_raw))


def test_inputs_and_json_path_are_checked_before_any_part(tmp_path):
    with pytest.raises(bench.BenchError, match=r"^--raw: '.*nothing': expected the raw "):
        bench.check_inputs(["prepare"], str(tmp_path / "nothing"))
    bench.check_inputs(["models"], str(tmp_path / "nothing"), ngsim_raw=str(tmp_path))
    with pytest.raises(bench.BenchError, match=r"^--ckpt: '.*last\.ckpt': expected a "):
        bench.check_inputs(["infer"], str(tmp_path), ckpt=str(tmp_path / "last.ckpt"))
    with pytest.raises(bench.BenchError, match=r"^--json: .*: is a folder"):
        bench.check_json(str(tmp_path))
    (tmp_path / "f").write_text("x")
    with pytest.raises(bench.BenchError, match=r"^--json: .*f: is a file \(expected a folder"):
        bench.check_json(str(tmp_path / "f" / "out.json"))
    with pytest.raises(bench.BenchError, match=r"^--json: .*: is an input of this command"):
        bench.check_json(str(tmp_path / "f"), [str(tmp_path / "f")])
    bench.check_json(str(tmp_path / "raw.json"), [str(tmp_path)])  # beside the inputs: fine
    assert (tmp_path / "f").read_text() == "x"
    out = tmp_path / "new" / "deeper" / "bench.json"  # a missing folder is made, as mkdir -p
    bench.check_json(str(out))
    bench.write_json(out, {"rows": [{"metric": "m", "ours": 1.5}]})
    assert '"ours": 1.5' in out.read_text()
    assert [p.name for p in out.parent.iterdir()] == ["bench.json"]  # no temp file left


def test_prepare_removes_only_its_own_folders(tmp_path):
    own = tmp_path / "own"
    (own / "run0").mkdir(parents=True)
    user = tmp_path / "user"
    user.mkdir()
    (user / "keep").write_text("x")
    (own / "link").symlink_to(user)
    for folder in (user, own / "link", own, own / "run0" / ".." / ".." / "user"):
        with pytest.raises(AssertionError, match="refusing to remove"):
            bench._remove_own(folder, own)
    assert (user / "keep").read_text() == "x"
    bench._remove_own(own / "run0", own)
    assert not (own / "run0").exists()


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


def test_help_prepare_and_file_evaluate_do_not_import_torch(apollo_raw, synthetic_scenes,
                                                            tmp_path):
    """The preparation and scoring submission files never need torch (seconds of start-up on
    this machine): neither ``grip --help``, a whole ``grip prepare apolloscape`` nor
    ``grip evaluate --pred --gt --objects`` may import it."""
    import subprocess
    import sys

    from grip_lightning.data.contract import load_split
    from grip_lightning.eval.submission import export_ground_truth

    gt, objects = export_ground_truth(load_split(synthetic_scenes, "test"), tmp_path, "test")
    pred = tmp_path / "pred.txt"  # every scored object 1 m off in x: WSADE = 1
    pred.write_text("".join(f"{f} {o} {t} {float(x) + 1:.4f} {y}\n" for f, o, t, x, y in
                            (line.split() for line in gt.read_text().splitlines())))
    code = ("import sys\nfrom grip_lightning.cli.main import main\n"
            "try:\n    main(sys.argv[1:])\nexcept SystemExit:\n    pass\n"
            "print('torch imported:', 'torch' in sys.modules)\n")
    for args in (["--help"], ["prepare", "apolloscape", "--raw", str(apollo_raw), "--out",
                              str(tmp_path), "--quiet"],
                 ["evaluate", "--pred", str(pred), "--gt", str(gt), "--objects", str(objects)]):
        r = subprocess.run([sys.executable, "-c", code, *args], capture_output=True,
                           text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        assert r.stdout.strip().endswith("torch imported: False"), (args, r.stdout[-300:])
    assert (tmp_path / "apolloscape" / "train.parquet").is_file()
    assert "official rule: WSADE=1.0000" in r.stdout, r.stderr  # the last run (evaluate) scored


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



#: A small GRIP++: the plumbing does not depend on the model's size
TINY = {"num_blocks": 1, "num_seq2seq": 2, "r": 4, "hidden_channels": 8}
UNITS = ("train scenes/s b64", "infer s/1000 obj b128", "infer s/1000 obj b1")


def _compile_table(rows: list[dict]) -> str:
    return bench.format_table({"threads": 1, "repeats": 1, "rows": rows})


def test_compile_bench_rows(synthetic_scenes):
    """(a) fused, (b) plain torch, (c) "compiled" (b), on the same batches in one run, each
    ratio from this run's figures, the compile time apart. torch.compile itself is replaced
    by the identity here: Dynamo alone takes minutes to trace even this small net on the
    2-core host (inductor, 15-20 min for the full part); the real compile runs in ``grip
    bench compile``. What is real: the three variants, the timing, the rows, the table."""
    import torch

    compiled = []

    def identity(model):
        compiled.append(model)
        return model

    torch.set_num_threads(1)
    rows = bench.bench_compile("", repeats=2, data=synthetic_scenes, net=TINY,
                               compiler=identity, steps=1, b1_scenes=6, b128_scenes=15)
    table = _compile_table(rows)
    print(table)
    by = {r["metric"]: r for r in rows}
    # one compiled net for training, one for both inference batch sizes, both plain torch
    assert [m.backend for m in compiled] == ["torch", "torch"]
    for unit in UNITS:
        fused = by[f"{unit}: {bench.FUSED}"]
        assert fused["ours"] > 0 and fused["speedup"] is None
        for variant in (bench.PLAIN, bench.COMPILED):
            r = by[f"{unit}: {variant}"]
            speed = r["ours"] / fused["ours"] if unit.startswith("train") else \
                fused["ours"] / r["ours"]
            assert r["speedup"] == pytest.approx(speed, rel=0.02, abs=0.01), (unit, variant)
            assert f"{r['speedup']:g}x" in table
    for name in ("train", "infer b128", "infer b1"):
        r = by[f"compile s: {name} (c)"]
        assert isinstance(r["ours"], float) and r["speedup"] is None
        assert r["note"].endswith("; 0 graph(s) compiled")  # the identity compiles nothing
        assert r["note"] in table
    # plain torch computes the fused path's function (to float32 rounding)
    assert 0 <= by["compiled (c) vs fused: max |pred diff| m"]["ours"] < 1e-3


def test_compile_bench_failure_is_a_row(synthetic_scenes):
    """A compile that fails (here a stand-in that raises, as inductor does without a C++
    compiler) becomes labelled rows with the reason; the eager variants are still timed."""
    import torch

    class NoCompiler(torch.nn.Module):
        def __init__(self, net):
            super().__init__()
            self.net = net

        def forward(self, *args, **kwargs):
            raise RuntimeError("InvalidCxxCompiler: no working C++ compiler found")

    torch.set_num_threads(1)
    rows = bench.bench_compile("", repeats=1, data=synthetic_scenes, net=TINY,
                               compiler=NoCompiler, steps=1, b1_scenes=2, b128_scenes=4)
    by = {r["metric"]: r for r in rows}
    for unit in UNITS:
        assert by[f"{unit}: {bench.PLAIN}"]["ours"] > 0
        failed = by[f"{unit}: {bench.COMPILED}"]
        assert failed["ours"] == "failed" and failed["speedup"] is None
        assert failed["note"] == "RuntimeError: InvalidCxxCompiler: no working C++ compiler found"
    assert by["compile s: train (c)"]["ours"] == "failed"
    assert by["compiled (c) vs fused: max |pred diff| m"]["ours"] == "n/a"
    table = _compile_table(rows)
    print(table)
    assert "    (RuntimeError: InvalidCxxCompiler: no working C++ compiler found)" in table
    assert any(line.split()[-3:] == ["failed", "-", "-"] for line in table.splitlines())


def test_compile_bench_flags_a_miscompile(synthetic_scenes):
    """Compiled code that computes something else (inductor did: with ``nonzero`` traced,
    every decoded step came out as the last, 97 m off) is flagged, not reported as fast.
    The stand-in here shifts every forecast by 1 cm."""
    import torch

    class Shifted(torch.nn.Module):
        def __init__(self, net):
            super().__init__()
            self.net = net

        def forward(self, *args, **kwargs):
            return self.net(*args, **kwargs) + 0.01

    torch.set_num_threads(1)
    rows = bench.bench_compile("", repeats=1, data=synthetic_scenes, net=TINY,
                               compiler=Shifted, steps=1, b1_scenes=2, b128_scenes=4)
    gap = rows[-1]
    assert gap["metric"] == "compiled (c) vs fused: max |pred diff| m"
    assert gap["ours"] == pytest.approx(0.01, rel=0.01)
    assert gap["note"] == "(c) computes another function: its figures do not count"
    assert gap["note"] in _compile_table(rows)


def test_latency_rows_give_the_counted_flops_and_their_rate(apollo_raw):
    """A latency is only as low as the small-matrix rate allows: each row says how much
    arithmetic a call is and the rate it ran at, beside the run's 1024^2 matmul rate; for
    the paper-size net and the net of the default config (make train's), each named."""
    import re

    res = bench.run(["latency"], raw=str(apollo_raw), repeats=1, threads=1, device="cpu")
    assert res["device"] == "cpu"
    table = bench.format_table(res)
    assert table.splitlines()[0].endswith("device: cpu")
    names = [(net, agents) for net in ("paper-size", "default config") for agents in (12, 120)]
    path = ("the batch path" if native.library() is None else
            "the one-scene path, its Seq2Seq and blocks " + (
                "in C calls (MKL sgemm_)" if native.blas_sgemm() is not None else "op by op"))
    assert [r["metric"] for r in res["rows"]] == [
        f"latency ms ({net}, 1 scene, {agents} agents)" for net, agents in names]
    for row in res["rows"]:
        assert row["ours"] > 0
        m = re.fullmatch(r"([\d.]+) MFLOP a call, counted by FlopCounterMode over one call; "
                         r"GFLOP/s at the median; fastest of (\d+) calls ([\d.]+) ms; (.+)",
                         row["note"])
        assert m, row["note"]
        assert float(m[1]) == pytest.approx(row["mflop"], abs=0.05)
        assert int(m[2]) == 100  # 20 per repeat, at least 5 repeats' worth
        assert float(m[3]) <= row["ours"]
        assert m[4] == path, m[4]
        # MFLOP / ms = GFLOP/s (the time rounded to 0.01 ms in the row)
        assert row["gflops"] == pytest.approx(row["mflop"] / row["ours"], rel=0.01)
        assert row["of_matmul"] == pytest.approx(row["gflops"] / res["matmul_gflops"], rel=1e-4)
        # and of the matmul rate sampled among the row's own calls (one sample per 20)
        assert row["matmul_during"] > 0
        assert row["of_matmul_during"] == pytest.approx(row["gflops"] / row["matmul_during"],
                                                        rel=1e-4)
        line = next(x for x in table.splitlines() if x.startswith(row["metric"]))
        assert line.split()[-3:] == [f"{row['gflops']:.1f}", f"{100 * row['of_matmul']:.3g}%",
                                     f"{100 * row['of_matmul_during']:.3g}%"]
    by = {name: r for name, r in zip(names, res["rows"], strict=True)}
    # the Seq2Seq's products are counted although the fused call runs them in C (counted on
    # the step-by-step path): for 12 agents they are ~33 of the paper-size net's ~36 MFLOP
    assert by["paper-size", 12]["mflop"] > 15
    for net in ("paper-size", "default config"):
        # about 10x the agents: about 10x the arithmetic
        assert 5 < by[net, 120]["mflop"] / by[net, 12]["mflop"] < 20
    # the default net (r 60: 4x each net's GRU products, one net instead of 3; 2 eval turns)
    # is more arithmetic a call
    assert by["default config", 12]["mflop"] > 2 * by["paper-size", 12]["mflop"]
    assert res["nets"]["default config"].startswith(
        "configs/apolloscape_grip_pp.yaml's net (make train's): dropout 0.3, trainable_graph "
        "false, num_seq2seq 1, r 60")
    assert "size_input true" in res["nets"]["default config"]  # its latency scenes carry sizes
    assert "default config: configs/apolloscape_grip_pp.yaml's net" in table
    head = next(x for x in table.splitlines() if x.startswith("metric"))
    assert head.split()[-4:] == ["GFLOP/s", "of", "matmul", "while"]


def test_flop_count_equals_a_hand_count():
    """``flops.counted`` is FlopCounterMode's count of the matrix products: for two Linear
    layers the hand count, 2 FLOPs a multiply-add, forward and forward + backward."""
    import torch

    from grip_lightning.experiments import flops

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 5), torch.nn.ReLU(), torch.nn.Linear(5, 2))
    x = torch.randn(7, 3)  # 7 "scenes" of 3 features; x needs no gradient
    forward = 2 * 7 * 3 * 5 + 2 * 7 * 5 * 2  # x W1^T, h W2^T
    assert flops.counted(lambda: net(x)) == forward == 350
    # backward: dh = dy W2 and dW2 = dy^T h (layer 2), dW1 = dh^T x (layer 1; no dx)
    backward = 2 * 7 * 2 * 5 + 2 * 2 * 7 * 5 + 2 * 5 * 7 * 3
    assert flops.counted(lambda: net(x).sum().backward()) == forward + backward == 840
    # a row's fields: MFLOP a unit, and GFLOP/s at that many units a second
    assert flops.rate(840 / 7 / 1e6, 1e6) == {"mflop": 0.0, "gflops": 0.12}
    assert flops.rate(2.5, 400.0) == {"mflop": 2.5, "gflops": 1.0}


def test_fraction_is_the_rate_over_the_matmul_rate():
    from grip_lightning.experiments import flops

    rows = [{"metric": "a", "ours": 1.0, "authors": None, "speedup": None, "gflops": 30.0,
             "matmul_during": 60.0},
            {"metric": "b", "ours": 2.0, "authors": None, "speedup": None},
            {"metric": "c", "ours": 3.0, "authors": None, "speedup": None, "gflops": 12.0,
             "matmul_during": None}]
    flops.add_fractions(rows, 120.0)
    assert rows[0]["of_matmul"] == 0.25 and rows[0]["of_matmul_during"] == 0.5
    assert "of_matmul" not in rows[1] and "of_matmul_during" not in rows[1]
    assert rows[2]["of_matmul"] == 0.1 and "of_matmul_during" not in rows[2]
    table = bench.format_table({"threads": 1, "repeats": 1, "rows": rows,
                                "matmul_gflops": 120.0})
    assert [x.split()[-3:] for x in table.splitlines()[-3:]] == [
        ["30.0", "25%", "50%"], ["-", "-", "-"], ["12.0", "10%", "-"]]
    assert "1024^2 matmul: 120.0 GFLOP/s in this run" in table


def _tiny_config(tmp_path, batch_size=4):
    """The default config with a small net and batch (the plumbing does not depend on size)."""
    import yaml

    cfg = yaml.safe_load(bench.DEFAULT_CONFIG.read_text())
    cfg["model"]["net"]["init_args"].update(r=2, hidden_channels=8, num_blocks=1,
                                            num_seq2seq=1)
    cfg["data"]["batch_size"] = batch_size
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_config_net_is_linked_as_grip_fit_links_it(synthetic_scenes):
    """The default config's net: its init_args, hops / max_agents from its data section,
    history / future from the prepared data's manifest; its DataModule at its batch size."""
    import yaml

    from grip_lightning.data.contract import read_manifest
    from grip_lightning.models import GripPP

    cfg = yaml.safe_load(bench.DEFAULT_CONFIG.read_text())
    c = bench.config_net(bench.DEFAULT_CONFIG, synthetic_scenes)
    assert c.label == "default config" and isinstance(c.net, GripPP)
    args = c.net.init_args
    assert {k: args[k] for k in cfg["model"]["net"]["init_args"]} == \
        cfg["model"]["net"]["init_args"]
    assert (args["r"], args["trainable_graph"], args["eval_rotations"]) == (60, False, 2)
    assert (args["hops"], args["max_agents"]) == (cfg["data"]["hops"], cfg["data"]["max_agents"])
    manifest = read_manifest(synthetic_scenes)
    assert (args["history"], args["future"]) == (manifest["history"], manifest["future"])
    assert c.datamodule.hparams.batch_size == cfg["data"]["batch_size"] == 32
    assert c.module["loss"] == cfg["model"]["loss"] and "net" not in c.module
    assert bench.config_changes(bench.DEFAULT_CONFIG) == {
        "trainable_graph": False, "r": 60, "eval_rotations": 2, "canonical_frame": True,
        "agent_types": 5, "num_seq2seq": 1, "attention_layers": 1, "dropout": 0.3,
        "size_input": True}
    assert bench.config_label("elsewhere/mine.yaml") == "mine.yaml"


def test_train_bench_times_the_default_config_beside_the_paper_size_net(synthetic_scenes):
    """Two rows, one per net, each named (the default config's at its batch size, 32); each
    with its counted MFLOP a scene and the GFLOP/s they ran at."""
    import torch

    torch.set_num_threads(1)
    rows = bench.bench_train("", repeats=1, data=synthetic_scenes, steps=2, warmup=1)
    assert [r["metric"] for r in rows] == ["train scenes/s (paper-size, batch 64, wsade)",
                                           "train scenes/s (default config, batch 32, wsade)"]
    paper, default = rows
    assert paper["authors"] == bench.AUTHORS["train_scenes_per_s"]
    assert default["authors"] is None
    for r in rows:
        assert r["ours"] > 0 and r["mflop"] > 0
        assert r["gflops"] == pytest.approx(r["mflop"] * r["ours"] / 1000, rel=0.01)
        assert r["note"].startswith(f"{r['mflop']:.2f} MFLOP a scene, counted by "
                                    "FlopCounterMode over one run of the 2 batches every "
                                    "timed run takes (forward + loss + backward)")


def test_train_loop_runs_the_batches_it_counted(synthetic_scenes):
    """Every run (the counted one too) starts at the same epoch's first batch, augmentation
    included: the counted FLOPs are those of each timed run."""
    import torch

    from grip_lightning.data import ScenesDataModule
    from grip_lightning.experiments import flops
    from grip_lightning.models import GripPP
    from grip_lightning.train.module import GripModule

    torch.manual_seed(0)
    dm = ScenesDataModule(str(synthetic_scenes), batch_size=8, rotate_p=0.5)
    loop = bench._TrainLoop(GripModule(GripPP(**TINY), loss="wsade"), dm, torch.device("cpu"))
    loop.count(3)
    scenes = loop.run(3)[0]
    assert scenes == loop.counted_scenes > 8  # more than one batch
    assert flops.counted(lambda: loop._steps(3)) == pytest.approx(loop.mflop * 1e6 * scenes,
                                                                  rel=1e-12)
    first = [b.pos.clone() for b, _ in zip(loop._batches(), range(2), strict=False)]
    second = [b.pos for b, _ in zip(loop._batches(), range(2), strict=False)]
    assert all(torch.equal(x, y) for x, y in zip(first, second, strict=True))


def test_bench_device_cuda_without_a_gpu_is_one_line(apollo_raw, capsys):
    import torch
    from conftest import grip_in_process

    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    rc, out, err = grip_in_process(["bench", "latency", "--device", "cuda", "--raw",
                                    apollo_raw], capsys)
    assert rc == 2 and out == ""
    assert err.startswith("grip: error: --device cuda: this torch sees no CUDA GPU")


def test_infer_times_a_mixed_precision_in_turns_with_float32(synthetic_scenes, monkeypatch,
                                                            tmp_path):
    """``--precision bf16``: both precisions of both nets in the same run (a ratio of one
    sitting), and the check against float32 on the same split; every timed row with its
    counted MFLOP a scene and GFLOP/s."""
    import torch

    from grip_lightning.deploy.predictor import Predictor
    from grip_lightning.models import GripPP

    def small(ckpt, device=None, precision="32"):  # noqa: ANN001, ANN202
        torch.manual_seed(0)
        net = GripPP(hidden_channels=8, r=2, num_seq2seq=1, num_blocks=1)
        return Predictor(net, device=device, precision=precision)

    monkeypatch.setattr(bench, "_prepared", lambda raw, tmp: synthetic_scenes)
    monkeypatch.setattr(bench, "_predictor", small)
    config = _tiny_config(tmp_path)
    rows = {r["metric"]: r for r in bench.bench_infer("unused", repeats=2, precision="bf16",
                                                      config=config)}
    timed = [f"infer s/1000 objects ({net}, batch {bs}{prec})" for bs in (1, 128)
             for net in ("paper-size", "tiny.yaml") for prec in ("", ", bf16")]
    assert list(rows) == [*timed, "infer bf16: max |forecast - float32's| m",
                          "infer bf16: test WSADE - float32's"]
    for bs in (1, 128):
        for net in ("paper-size", "tiny.yaml"):
            full, mixed = rows[f"infer s/1000 objects ({net}, batch {bs})"], \
                rows[f"infer s/1000 objects ({net}, batch {bs}, bf16)"]
            assert full["speedup"] is None
            assert (full["authors"] is not None) == (net == "paper-size")
            assert mixed["authors"] is None  # the stored reference is float32's
            # both rounded in the table (to 2 and 4 decimals): compare within that rounding
            assert mixed["speedup"] == pytest.approx(full["ours"] / mixed["ours"], abs=0.01)
            assert mixed["mflop"] == full["mflop"] > 0  # counted once, in float32
            assert mixed["note"].startswith("speed-up over float32, in turns in this run; ")
            # the note gives the count to 2 decimals, the row to 3: parsed, not re-formatted
            head, tail = full["note"].split(" MFLOP a scene, ", 1)
            assert float(head) == pytest.approx(full["mflop"], abs=0.0051)
            assert tail == ("counted by FlopCounterMode over one forward of each batch of "
                            "the 15 test scenes; GFLOP/s = that x scenes/s")
    assert 0 < rows["infer bf16: max |forecast - float32's| m"]["ours"] < 0.5
    plain = [r["metric"] for r in bench.bench_infer("unused", repeats=1, config=config)]
    assert plain == [f"infer s/1000 objects ({net}, batch {bs})" for bs in (1, 128)
                     for net in ("paper-size", "tiny.yaml")]


def test_infer_rates_are_counted_flops_over_the_rows_time(synthetic_scenes, tmp_path,
                                                          monkeypatch):
    """GFLOP/s = MFLOP a scene x scenes a second, the scenes a second from the row's own
    s/1000 objects; at batch 1, past ``B1_FLOP_SCENES`` scenes, the count is of that many
    spread over the split."""
    from grip_lightning.data.contract import load_split

    monkeypatch.setattr(bench, "B1_FLOP_SCENES", 5)
    rows = bench.bench_infer("", repeats=1, data=synthetic_scenes, config=_tiny_config(tmp_path))
    test = load_split(synthetic_scenes, "test")
    objects = int(test.scored.sum())
    for r in rows:
        scenes_per_s = test.num_scenes / (r["ours"] * objects / 1000)
        assert r["gflops"] == pytest.approx(r["mflop"] * scenes_per_s / 1000, rel=0.01)
        how = ("the forwards of 5 test scenes spread over the split" if "batch 1)" in
               r["metric"] else "one forward of each batch of the 15 test scenes")
        assert how in r["note"]


def test_the_config_is_checked_before_any_part(tmp_path):
    with pytest.raises(bench.BenchError, match=r"^--config: '.*none\.yaml': expected the config "
                                               r"whose net is timed beside the paper-size"):
        bench.check_inputs(["train"], str(tmp_path), config=tmp_path / "none.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("model:\n  lr: 0.1\n")
    with pytest.raises(bench.BenchError, match=r"^config: .*bad\.yaml: no model\.net\.class_path$"):
        bench.check_inputs(["latency"], str(tmp_path), config=bad)
    bench.check_inputs(["prepare"], str(tmp_path), config=bad)  # a part that does not read it
    bench.check_inputs(["infer"], str(tmp_path))  # the default config


def test_op_profile_groups_self_times_and_names_the_largest_others():
    """Each event in one group; the groups add up to the total; the shares and the step
    time follow from the sums (an independent sum here)."""
    from grip_lightning.experiments import op_profile

    events = [("aten::bmm", 500.0), ("aten::mm", 100.0), ("grip::gru_cell", 80.0),
              ("grip::gru_cellBackward", 70.0), ("Optimizer.step#Adam.step", 10.0),
              ("aten::_fused_adam_", 5.0), ("enumerate(DataLoader)#_SingleProcess", 15.0),
              ("aten::copy_", 120.0), ("aten::fill_", 60.0), ("aten::copy_", 40.0)]
    prof = op_profile.group_self_times(events, steps=2)
    assert prof.total_us == pytest.approx(sum(us for _, us in events))
    assert prof.group_us == {"matrix products": 600.0, "grip's C kernels": 150.0,
                             "optimizer": 15.0, "data loading": 15.0,
                             "other torch operators": 220.0, "outside torch operators": 0.0}
    assert prof.share("matrix products") == pytest.approx(0.6)
    assert prof.step_ms() == pytest.approx(1000.0 / 2 / 1e3)
    assert prof.other_us == {"aten::copy_": 160.0, "aten::fill_": 60.0}
    text = prof.describe(top=1)
    assert text.startswith("matrix products 60.0 %; grip's C kernels 15.0 %; optimizer 1.5 %")
    assert text.endswith("largest others: aten::copy_ 16.0 %")
    with pytest.raises(ValueError, match="steps must be at least 1"):
        op_profile.group_self_times(events, steps=0)
    # given the wall time, what the operators leave of it is its own group, in the shares
    timed = op_profile.group_self_times(events, steps=2, wall_us=1250.0)
    assert timed.group_us["outside torch operators"] == pytest.approx(250.0)
    assert timed.share("matrix products") == pytest.approx(600 / 1250)
    assert "outside torch operators 20.0 %" in timed.describe()
    assert "outside" not in prof.describe()  # no wall time: no such group printed
    # operators adding up to more than the wall (the profiler's rounding): none outside
    assert op_profile.group_self_times(events, 2, wall_us=900.0).group_us[
        "outside torch operators"] == 0.0


def test_fused_kernels_show_by_name_in_a_profile():
    """The eager twins of grip's operators are autograd Functions named after them, so a
    profile (and ``op_profile``) finds the C kernels' time by name, forward and backward."""
    import torch
    from torch.profiler import profile

    from grip_lightning.experiments import op_profile
    from grip_lightning.models.fast import ops

    if native.library() is None:
        pytest.skip("no C compiler: the operators run their torch fallback")
    s, m, h = 1, 5, 4
    gi, gh = (torch.randn(s, m, 3 * h, requires_grad=True) for _ in range(2))
    hidden = torch.randn(s, m, h, requires_grad=True)
    with profile() as prof:
        out = ops._GRU_EAGER(gi, gh, torch.randn(s, 1, h), hidden, None)
        out[0].sum().backward()
    names = {e.key for e in prof.key_averages()}
    assert {"grip::gru_cell", "grip::gru_cellBackward"} <= names
    assert op_profile.group_of("grip::gru_cellBackward") == "grip's C kernels"
    # the attention's kernel: products (FlopCounterMode counts its FLOPs as matmuls')
    qkv = torch.randn(2, 3, 2, 48, requires_grad=True)
    bias = torch.randn(2, 3, 3, 1, requires_grad=True)
    with profile() as prof:
        ops.attend(qkv, bias, torch.ones(2, 2, 3, dtype=torch.bool), 1, 0.25).sum().backward()
    names = {e.key for e in prof.key_averages()}
    assert {"grip::attend", "grip::attendBackward"} <= names
    assert {op_profile.group_of(n) for n in ("grip::attend", "grip::attendBackward")} == {
        "matrix products"}


def test_profile_part_splits_each_nets_step_and_rates_its_products(synthetic_scenes):
    """Two rows a net for its training step and two for its batch-128 inference: the
    profiled step / batch (its groups' shares in the note, what ran outside any operator
    among them) and the products' share, with their counted FLOPs over their own time
    (``run`` adds that rate's fraction of the CPU's matmul rate, as for the train rows)."""
    import itertools

    import torch

    from grip_lightning.data import ScenesDataModule
    from grip_lightning.data.contract import load_split

    torch.set_num_threads(1)
    rows = bench.bench_profile("", repeats=1, data=synthetic_scenes, steps=2, warmup=1)
    assert [r["metric"] for r in rows] == [
        "train step ms (paper-size, batch 64, profiled)",
        "train products, % of the step (paper-size, batch 64)",
        "train step ms (default config, batch 32, profiled)",
        "train products, % of the step (default config, batch 32)",
        "infer batch ms (paper-size, batch 128, profiled)",
        "infer products, % of the batch (paper-size, batch 128)",
        "infer batch ms (default config, batch 128, profiled)",
        "infer products, % of the batch (default config, batch 128)"]
    test_scenes = load_split(synthetic_scenes, "test").num_scenes
    batches = -(-test_scenes // 128)
    for i, (step, products) in enumerate(zip(rows[::2], rows[1::2], strict=True)):
        unit = "steps" if i < 2 else "batch" + ("es" if batches > 1 else "") + \
            " of the test split"
        assert step["ours"] > 0 and step["note"].startswith(
            f"time over {2 if i < 2 else batches} {unit}: matrix products ")
        assert "largest others: " in step["note"] and "outside torch operators" in step["note"]
        # the C kernels are timed as theirs; the fused Seq2Seq's (grip::seq2seq_gru, and its
        # kernels called straight at inference, no torch operator around them) count as
        # products, so only the paper-size training step (its blocks' grip:: operators) is
        # sure to show some
        kernels = re.search(r"grip's C kernels ([0-9.]+) %", step["note"])
        assert kernels and (float(kernels.group(1)) > 0 or i > 0), step["note"]
        assert 0 < products["ours"] < 100
        assert products["mflop"] > 0 and products["gflops"] > 0
        # the products' time implied by the rate is their share of the profiled step
        if i < 2:
            dm = ScenesDataModule(str(synthetic_scenes),
                                  batch_size=64 if "paper" in step["metric"] else 32)
            scenes, per = sum(b.pos.shape[0] for b in itertools.islice(
                itertools.cycle(dm.train_dataloader()), 2)), 2
        else:
            scenes, per = test_scenes, batches
        implied_ms = products["mflop"] * scenes / products["gflops"] / per
        assert implied_ms == pytest.approx(step["ours"] * products["ours"] / 100, rel=0.05)


def test_matmul_probe_is_the_median_of_its_samples(monkeypatch):
    """A row's "while" rate: the median of the 1024^2 rates sampled between its runs, each
    sample the best (shortest) of its burst; none before the first sample."""
    probe = bench.MatmulProbe(n=8, burst=3)
    assert probe.gflops() is None
    times = iter([4e-6, 1e-6, 2e-6,  8e-6, 9e-6, 8e-6,  2e-6, 2e-6, 4e-6])
    monkeypatch.setattr(bench, "_timed", lambda fn: (fn(), next(times))[1])
    for _ in range(3):
        probe.sample()
    flop = 2 * 8**3
    assert probe.samples == pytest.approx([flop / 1e-6 / 1e9, flop / 8e-6 / 1e9,
                                           flop / 2e-6 / 1e9])
    assert probe.gflops() == round(flop / 2e-6 / 1e9, 1)
