"""Raw trajectory formats -> the Parquet scene contract. Knows nothing about torch.

The contract (one folder per dataset: ``{split}.parquet`` + ``manifest.json``) is the seam
between this package and ``grip_lightning``; see ``grip_lightning.prep.scenes`` for its columns.
"""

from grip_lightning.prep.errors import PrepareError

__all__ = ["PrepareError"]
