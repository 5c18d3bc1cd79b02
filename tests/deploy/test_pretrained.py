"""The released model loads on a fresh clone (no training) and scores on the prepared test
split exactly what its card says (docs/model_card.md, its figures file beside the weights)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
from conftest import grip_in_process

from grip_lightning.deploy.predictor import Predictor
from grip_lightning.pretrained import card, resolve

CARD = Path(__file__).resolve().parents[2] / "docs" / "model_card.md"


def test_the_released_file_is_what_its_card_names() -> None:
    path = resolve("pretrained")
    assert path is not None and path.is_file()
    figures = card("pretrained")
    assert hashlib.sha256(path.read_bytes()).hexdigest() == figures["sha256"]
    assert path.stat().st_size < 8 * 2**20  # small enough to keep in the repository
    p = Predictor.load("pretrained")
    assert p.source == str(path) and type(p.net).__name__ == "GripPP"
    assert sum(t.numel() for t in p.net.parameters()) == figures["parameters"]


def test_the_released_model_scores_what_its_card_says(prepared_apollo: Path, tmp_path: Path,
                                                      capsys) -> None:
    out = tmp_path / "eval.json"
    rc, stdout, err = grip_in_process(["evaluate", "--ckpt", "pretrained", "--data",
                                       prepared_apollo, "--split", "test", "--json", out], capsys)
    assert rc == 0, stdout + err
    got = json.loads(out.read_text())["metrics"]
    figures = card("pretrained")["test"]
    for key in ("wsade", "wsfde"):
        assert got[key] == pytest.approx(figures[key], abs=1e-4), key
    text = CARD.read_text()
    assert f"{figures['wsade']:.4f}" in text and f"{figures['wsfde']:.4f}" in text
