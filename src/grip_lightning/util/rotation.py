"""The one rotation formula: counter-clockwise R(θ) (x, y) = (c x - s y, s x + c y).

Written once for numpy arrays and torch tensors alike (any broadcastable shapes), so the
collator's augmentation, the model's eval-time turns and canonical frame, the one-scene
path and the figures turn points with the same products in the same order: their results
then agree to the bit where their inputs do.
"""

from __future__ import annotations

from typing import TypeVar

A = TypeVar("A")


def turn_xy(x: A, y: A, c: object, s: object) -> tuple[A, A]:
    """(x, y) turned by the angle whose cosine and sine are ``c`` and ``s``."""
    return c * x - s * y, s * x + c * y  # type: ignore[operator]
