"""The data errors, in a module without heavy imports: the ``grip`` entry point catches them
(as ``GripError``) before it knows which verb (and which libraries) will run."""

from grip_lightning.util.errors import GripError


class ContractError(GripError):
    """A prepared folder that is missing or does not follow the scene contract."""


class HistoryError(GripError, ValueError):
    """On-line history rows (``data.online.scene_arrays``, ``Predictor.predict``) that the
    model cannot read as given."""
