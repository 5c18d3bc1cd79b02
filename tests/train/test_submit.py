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
    import torch  # the submission's forecast is averaged over mirrors too (the overlay's)

    hp = torch.load(run / "checkpoints" / "last.ckpt", weights_only=True)["hyper_parameters"]
    assert hp["net"]["init_args"]["eval_mirror"] is True
    assert "test (official rule)" not in out  # the test split was trained on
    sub = tmp_path / "submission.txt"
    rc, out, err = grip_in_process(["predict", "--ckpt", run, "--data", synthetic_scenes,
                                    "--split", "submit", "--out", sub], capsys)
    assert rc == 0, out + err
    n = load_split(synthetic_scenes, "submit").num_scenes
    assert f"{n} sequences" in out and "format check passed" in out
