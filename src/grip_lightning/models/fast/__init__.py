"""The CPU speed layer of GRIP++: drop-in fast paths for the modules of ``grip_pp``.

``GripPP(backend="auto")`` runs its modules through these functions; ``backend="torch"``
runs the modules' own ``forward`` (plain torch, the reference). Both compute the same
function of the same parameters (one state dict), which the equivalence tests check:

* ``block_forward``: a graph-conv block with a cheaper dropout mask, the temporal conv as
  one GEMM, and in training the BatchNorm / dropout / shift / ReLU passes fused in C;
* ``fused_seq2seq``: the Seq2Seq ensemble with its nets' weights stacked (one batched
  matmul for all nets), GRU steps in C, decoders stopped at each row's horizon.

The C kernels (``gru_cell.c``, ``gcn_block.c``) are compiled on first use and loaded by
``native``; without a compiler, or with ``GRIP_NATIVE=0``, the fast path uses torch ops
in their place. Under tracing / export / compile it uses plain ops too (``tracing``).
"""

from grip_lightning.models.fast import tail
from grip_lightning.models.fast.block import block_forward
from grip_lightning.models.fast.seq2seq import drop_cache, fused_seq2seq
from grip_lightning.models.fast.tracing import tracing

__all__ = ["block_forward", "drop_cache", "fused_seq2seq", "tail", "tracing"]
