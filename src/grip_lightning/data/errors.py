"""The contract's error type, in a module without heavy imports: the ``grip`` entry point
catches it before it knows which verb (and which libraries) will run."""

from grip_lightning.util.errors import GripError


class ContractError(GripError):
    """A prepared folder that is missing or does not follow the scene contract."""
