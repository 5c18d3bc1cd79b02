"""``data.batch.rotate``: the one rotation of ``grip_lightning.data`` (augmentation,
``to_world``, ``split_labels``)."""

from __future__ import annotations

import math

import torch

from grip_lightning.data.batch import rotate


def test_rotate_turns_counter_clockwise_per_scene_and_inverse_undoes_it() -> None:
    p = torch.tensor([[[[1.0, 0.0], [0.0, 2.0]]], [[[3.0, 4.0], [-1.0, 0.5]]]])  # (2, 1, 2, 2)
    angle = torch.tensor([math.pi / 2, 0.3], dtype=torch.float64)
    got = rotate(p, angle)
    assert got.dtype == torch.float64 and got.shape == p.shape
    assert torch.allclose(got[0, 0], torch.tensor([[0.0, 1.0], [-2.0, 0.0]], dtype=torch.float64),
                          atol=1e-12)
    c, s = math.cos(0.3), math.sin(0.3)
    x, y = p[1, 0, :, 0].double(), p[1, 0, :, 1].double()
    assert torch.allclose(got[1, 0], torch.stack([c * x - s * y, s * x + c * y], -1),
                          atol=1e-12)
    assert torch.allclose(rotate(got, angle, inverse=True), p.double(), atol=1e-12)
    assert rotate(p[:0], angle[:0]).shape == (0, 1, 2, 2)  # an empty batch
