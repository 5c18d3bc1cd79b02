"""The speed layer of GRIP++: fused C kernels behind torch custom operators.

``GripPP`` (``grip_lightning.models.grip_pp``) has one forward; its modules call

* ``ops``: ``grip::gru_cell`` (a GRU step of the stacked Seq2Seq ensemble),
  ``grip::norm_drop_shift`` and ``grip::norm_add_relu`` (a graph-conv block's
  training-mode BatchNorm / dropout / shift / skip / ReLU passes), each with a fake
  implementation and a registered backward; inside, the C kernel (``native``: CPU float32)
  or the same math in torch ops (elsewhere, or with ``GRIP_NATIVE=0``);
* ``block``: the op-by-op pieces of a block where the fused operators do not apply (bit-mask
  dropout, the temporal conv as one GEMM).

The C sources (``gru_cell.c``, ``gcn_block.c``) are compiled on first use by ``native``.
"""

from grip_lightning.models.fast import ops

__all__ = ["ops"]
