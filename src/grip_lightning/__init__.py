"""grip-lightning: GRIP++ trajectory prediction on PyTorch Lightning."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("grip-lightning")
except PackageNotFoundError:  # running from a source tree without install
    __version__ = "0+unknown"
