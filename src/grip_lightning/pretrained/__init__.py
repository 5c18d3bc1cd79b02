"""The released models: trained weights shipped with the package, so a forecast needs no
training first. ``--ckpt pretrained`` (or ``Predictor.load("pretrained")``) is the default
config's model; its card is docs/model_card.md, its measured figures ``*.json`` beside it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

FOLDER = Path(__file__).resolve().parent
#: ``--ckpt`` name -> file in this folder
RELEASED = {"pretrained": "apolloscape_grip_pp.ckpt"}


def resolve(spec: str | Path) -> Path | None:
    """The released file ``spec`` names, or None when it names none."""
    name = RELEASED.get(str(spec))
    return FOLDER / name if name else None


def card(spec: str = "pretrained") -> dict[str, Any]:
    """The figures measured for a released model (what its test asserts and the card says)."""
    path = resolve(spec)
    if path is None:
        raise KeyError(spec)
    return json.loads(path.with_suffix(".json").read_text())
