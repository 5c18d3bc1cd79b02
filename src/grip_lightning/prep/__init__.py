"""Raw trajectory formats -> the Parquet scene contract. Knows nothing about torch.

The contract (one folder per dataset: ``{split}.parquet`` + ``manifest.json``) is the seam
between this package and the rest of ``grip_lightning`` (nothing here imports them but
``grip_lightning.data.contract``, the contract's own reader);
``grip_lightning.prep.scenes`` lists its columns.
"""

from grip_lightning.prep.errors import PrepareError

__all__ = ["PrepareError"]
