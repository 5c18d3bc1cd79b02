"""``make submit``'s pieces: the submit overlay trains on every labelled split plus the test
input's histories, keeps only last.ckpt, and predict writes a submission that checks."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from conftest import grip_in_process, tiny_fit_config

from grip_lightning.data import ScenesDataModule
from grip_lightning.data.contract import load_split

REPO = Path(__file__).resolve().parents[2]


def test_joined_train_split_and_test_input_histories(synthetic_scenes: Path) -> None:
    sub = yaml.safe_load((REPO / "configs" / "submit.yaml").read_text())["data"]
    dm = ScenesDataModule(data_dir=str(synthetic_scenes), **sub)
    got = dm.arrays(dm.hparams.train_split)
    parts = {s: load_split(synthetic_scenes, s) for s in ("train", "val", "test", "submit")}
    labelled = sum(parts[s].num_scenes for s in ("train", "val", "test"))
    assert got.num_scenes == labelled + 5 * parts["submit"].num_scenes
    # copy k of the test input (history k + 1): its observed frames fill steps
    # H-1-k .. 2H-2-k, so history ends at H-1 and the other observed frames are future
    big_h, n_sub = got.history, parts["submit"].num_scenes
    for k in range(5):
        first, last = labelled + k * n_sub, labelled + (k + 1) * n_sub
        rows = got.valid[got.offsets[first]:got.offsets[last]]
        steps = rows.any(axis=0).nonzero()[0]
        assert (steps.min(), steps.max()) == (big_h - 1 - k, 2 * big_h - 2 - k)
    with pytest.raises(ValueError, match="history length"):
        ScenesDataModule(data_dir=str(synthetic_scenes), transductive=True,
                         transductive_history=[]).arrays("train")


@pytest.mark.slow
def test_submit_overlay_trains_without_selection_and_predict_checks(
        tmp_path: Path, synthetic_scenes: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``grip fit`` and ``grip predict`` as make submit runs them, in this process (the
    entry point the console script calls; tests/train/test_train_cli.py and
    tests/eval/test_predict_evaluate.py run these verbs as subprocesses)."""
    cfg = tiny_fit_config(synthetic_scenes, tmp_path / "runs", max_epochs=2,
                          limit_train_batches=2)
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(cfg))
    rc, out, err = grip_in_process(["fit", "--config", path, "--config",
                                    REPO / "configs" / "submit.yaml", "--run.dir",
                                    tmp_path / "runs"], capsys)
    assert rc == 0, out + err
    run = tmp_path / "runs" / "apolloscape_grip_pp_submit"
    assert [p.name for p in (run / "checkpoints").iterdir()] == ["last.ckpt"]
    assert "test (official rule)" not in out  # the test split was trained on
    sub = tmp_path / "submission.txt"
    rc, out, err = grip_in_process(["predict", "--ckpt", run, "--data", synthetic_scenes,
                                    "--split", "submit", "--out", sub], capsys)
    assert rc == 0, out + err
    n = load_split(synthetic_scenes, "submit").num_scenes
    assert f"{n} sequences" in out and "format check passed" in out


def _make_n(*args: str) -> str:
    import shutil
    import subprocess

    if shutil.which("make") is None:
        pytest.skip("no make here")
    return subprocess.run(["make", "-n", *args], cwd=REPO, capture_output=True, text=True,
                          check=True).stdout.replace("\\\n", " ")


def test_make_submit_trains_each_member_and_predicts_their_ensemble() -> None:
    """``make submit``: one fit per member (the study overlay between the config and
    configs/submit.yaml, its own run), then one predict over every member's last.ckpt,
    without the mirror; one member is the one-model recipe, with it."""
    import shlex

    recipe = _make_n("submit")
    fits = [shlex.split(line) for line in recipe.splitlines() if " fit " in line]
    members = ["agent_attention_2", "time_attention", "epochs_70", "authors_heading",
               "agent_attention_2_epochs_70"]
    assert len(fits) == 6
    for argv, name in zip(fits, ["default", *members], strict=True):
        configs = [argv[i + 1] for i, a in enumerate(argv) if a == "--config"]
        middle = [] if name == "default" else [f"configs/study/{name}.yaml"]
        assert configs == ["configs/apolloscape_grip_pp.yaml", *middle, "configs/submit.yaml"]
        assert all((REPO / c).is_file() for c in configs)
        run = "apolloscape_grip_pp_submit" + ("" if name == "default" else f"_{name}")
        assert argv[argv.index("--run.name") + 1] == run
        assert not any(a.startswith("OMP_NUM_THREADS") for a in argv)
    (predict,) = [shlex.split(line) for line in recipe.splitlines() if " predict " in line]
    ckpts = [predict[i + 1] for i, a in enumerate(predict) if a == "--ckpt"]
    assert ckpts == [f"runs/apolloscape_grip_pp_submit{s}/checkpoints/last.ckpt"
                     for s in ["", *(f"_{m}" for m in members)]]
    assert predict[predict.index("--eval_mirror") + 1] == "false"
    # each fit trains on the folder prepare wrote and predict reads, not the config's
    assert {argv[argv.index("--data.data_dir") + 1] for argv in fits} == {
        predict[predict.index("--data") + 1]}

    one = _make_n("submit", "SUBMIT_MEMBERS=default")
    assert one.count(" fit ") == 1 and "--eval_mirror true" in one
    # two at a time: one thread each, each to its own log
    two = _make_n("-j2", "submit", "SUBMIT_MEMBERS=default epochs_70")
    fits = [line for line in two.splitlines() if " fit " in line]
    assert len(fits) == 2 and all(line.startswith("OMP_NUM_THREADS=1 ") for line in fits)
    assert "> runs/apolloscape_grip_pp_submit_epochs_70.log 2>&1" in two


def test_submit_members_are_the_configs_nets_with_their_overlays() -> None:
    """configs/submit.yaml changes what the members train on, never their nets: each member
    is the default's net with its study overlay, as measured on the folds (step 14's size
    input and dropout 0.3 included)."""
    from grip_lightning.experiments.ablation import compose

    def read(name: str) -> dict:
        return yaml.safe_load((REPO / "configs" / name).read_text())

    default = read("apolloscape_grip_pp.yaml")
    assert "model" not in read("submit.yaml")
    for member in ("", "agent_attention_2", "time_attention", "epochs_70", "authors_heading",
                   "agent_attention_2_epochs_70"):
        cfg = default if not member else compose(default, read(f"study/{member}.yaml"))
        net = compose(cfg, read("submit.yaml"))["model"]["net"]["init_args"]
        assert net == cfg["model"]["net"]["init_args"], member
        assert (net["size_input"], net["dropout"]) == (True, 0.3), member
