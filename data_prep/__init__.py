"""Raw trajectory formats -> the Parquet scene contract. Knows nothing about torch.

The contract (one folder per dataset: ``{split}.parquet`` + ``manifest.json``) is the seam
between this package and ``grip_lightning``; see ``data_prep.scenes`` for its columns.
"""

from data_prep.errors import PrepareError

__all__ = ["PrepareError"]
