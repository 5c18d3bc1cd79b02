"""The root of every refusal grip makes: bad input, a path it may not touch, a value out of
range. The ``grip`` entry point catches ``GripError`` and prints its one-line ``str()`` as
``grip: error: ...`` with exit status 2; anything else is a bug and keeps its traceback.

A module without imports, so the entry point can catch it before any verb's libraries load.
"""


class GripError(Exception):
    """An expected failure with a one-line message for users (``file[:line]: what``)."""
