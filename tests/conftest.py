"""Shared pytest fixtures. Keep each group under its own banner (several people add here)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

# One compute thread per test process (and the `grip` subprocesses tests start): pytest -n 2
# on 2 cores with 2 threads each oversubscribes, and OpenMP then stalls small ops badly.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ.setdefault("WANDB_MODE", "offline")

import pytest  # noqa: E402

# =====================================================================================
# Real data under ../shared/data (ApolloScape): raw folder, one prepared output per session
# Used by test_prepare_apolloscape.py, test_download.py and the datamodule/model tests.
# =====================================================================================

#: The repository's sibling ``shared/data`` folder (CI clones the repo beside ``shared/``).
SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
APOLLO_RAW = SHARED_DATA / "apolloscape"


@pytest.fixture(scope="session")
def apollo_raw() -> Path:
    """The real ApolloScape raw folder (prediction_train/, prediction_test/, the two zips)."""
    if not (APOLLO_RAW / "prediction_train").is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"CI: real ApolloScape data missing at {APOLLO_RAW}")
        pytest.skip(f"real ApolloScape data not found at {APOLLO_RAW} (expected ../shared/data "
                    "beside the repository)")
    return APOLLO_RAW


@pytest.fixture(scope="session")
def prepared_apollo(apollo_raw: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``<tmp>/apolloscape`` prepared once per session with the default options. Read only."""
    from grip_lightning.prep import apolloscape

    out = tmp_path_factory.mktemp("prepared")
    apolloscape.prepare(apollo_raw, out, progress=False)
    return out / apolloscape.DATASET


def _copy_apollo_raw(src: Path, dest: Path, recordings: list[str] | None = None) -> Path:
    """Copy (a subset of) a raw ApolloScape folder to ``dest`` as plain writable files.

    ``recordings``: names under prediction_train/ to copy (all when None). The zips are not
    copied. The shared files are read-only; copyfile does not carry their mode over.
    """
    (dest / "prediction_train").mkdir(parents=True)
    (dest / "prediction_test").mkdir()
    names = recordings or sorted(p.name for p in (src / "prediction_train").glob("*.txt"))
    for name in names:
        shutil.copyfile(src / "prediction_train" / name, dest / "prediction_train" / name)
    test_file = "prediction_test/prediction_test.txt"
    shutil.copyfile(src / test_file, dest / test_file)
    return dest


@pytest.fixture(scope="session")
def apollo_raw_copy(apollo_raw: Path):
    """Factory: ``apollo_raw_copy(dest, recordings=None)`` copies the real raw folder (or
    some of its recordings, plus the test file) to ``dest`` as writable files; returns dest."""

    def copy(dest: Path, recordings: list[str] | None = None) -> Path:
        return _copy_apollo_raw(apollo_raw, Path(dest), recordings)

    return copy


# ===================================================================== end real data ==
