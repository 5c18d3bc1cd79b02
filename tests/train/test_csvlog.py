"""The run folder's CSV logger: no false "files will be deleted" warning, and what it
keeps of an earlier metrics.csv."""

import csv
import warnings

from grip_lightning.train.csvlog import ResumableCSVLogger


def _logger(tmp_path, keep=None):
    return ResumableCSVLogger(save_dir=str(tmp_path), name="run", version="",
                              keep_through_epoch=keep)


def test_fresh_run_folder_with_grips_files_gives_no_deletion_warning(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text("seed_everything: 0\n")  # what LightningCLI writes first
    (run / "notes.txt").write_text("the user's\n")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        logger = _logger(tmp_path)
        logger.log_metrics({"train/loss": 1.5}, step=0)
        logger.save()
    assert not [w for w in caught if "deleted" in str(w.message)]
    assert (run / "config.yaml").read_text() == "seed_everything: 0\n"
    assert (run / "notes.txt").read_text() == "the user's\n"
    with open(run / "metrics.csv", newline="") as f:
        assert [r["train/loss"] for r in csv.DictReader(f)] == ["1.5"]


def test_resume_keeps_rows_through_the_checkpoint_epoch(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    with open(run / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["epoch", "step", "train/loss"])
        w.writeheader()
        w.writerows([{"epoch": e, "step": e, "train/loss": 2.0 - e / 10} for e in range(4)])
    logger = _logger(tmp_path, keep=1)
    logger.log_metrics({"epoch": 2, "train/loss": 0.5}, step=2)
    logger.save()
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["epoch"] for r in rows] == ["0", "1", "2"]
    assert rows[-1]["train/loss"] == "0.5"
