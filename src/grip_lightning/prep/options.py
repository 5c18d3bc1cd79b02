"""The options of ``grip prepare apolloscape|ngsim|table``: one dataclass each, one home.

Each field is an option of the prepared output (recorded in its manifest and fingerprint,
``asdict`` in field order) and a flag of its ``grip prepare`` verb: the field's type, default
and help text (``metadata["help"]``) are the flag's (``cli.options.add_dataclass_flags``),
and ``__post_init__`` refuses a bad value with the flag's one-line PrepareError, whether it
came from the command line or from Python. They live here, not beside their readers, so
that building the ``grip`` parser imports no Polars (this module needs nothing but
:mod:`grip_lightning.prep.errors`); ``apolloscape.Options``, ``ngsim.Options`` and
``table.Options`` are these classes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from grip_lightning.prep.errors import PrepareError

ApolloscapeSplit = Literal["by-file", "grip"]
TableSplit = Literal["time", "leave-one-out"]
#: NGSIM's time step once resampled from 10 Hz to 5 Hz (``prep.ngsim.DT_SECONDS``; a test
#: checks that they agree): ``--stride_s`` is a multiple of it.
NGSIM_DT_SECONDS = 0.2


# ------------------------------------------------------------------ grip prepare apolloscape
@dataclass(frozen=True)
class ApolloscapeOptions:
    """``grip prepare apolloscape``'s options (``prep.apolloscape.Options``)."""

    stride: int = field(default=1, metadata={"help": "frames between window starts"})
    split: ApolloscapeSplit = field(default="by-file", metadata={
        "help": "by-file: whole recordings per split; grip: the authors' interleaved "
        "every-5th-window split (leaks, for comparison only)"})
    val_frac: float = field(default=0.1, metadata={
        "help": "with by-file: the fraction of the recordings held out for val (at least one "
        "when > 0)"})
    test_frac: float = field(default=0.15, metadata={
        "help": "with by-file: the fraction of the recordings held out for test (at least "
        "one when > 0)"})
    seed: int = field(default=0, metadata={
        "help": "the seed of the by-file split's shuffle of the recordings", "at_least": 0})

    def __post_init__(self) -> None:
        if self.stride < 1:
            raise PrepareError(None, f"--stride must be >= 1, got {self.stride}")
        if self.split not in ("by-file", "grip"):
            raise PrepareError(None, f"--split must be by-file or grip, got {self.split!r}")
        for name in ("val_frac", "test_frac"):
            v = getattr(self, name)
            if not 0.0 <= v < 1.0:
                raise PrepareError(None, f"--{name} must be in [0, 1), got {v}")
        if self.val_frac + self.test_frac >= 1.0:
            raise PrepareError(None, "--val_frac + --test_frac must be < 1 (train would be empty)")
        if self.seed < 0:
            raise PrepareError(None, f"--seed must be >= 0, got {self.seed}")


# ------------------------------------------------------------------ grip prepare ngsim
@dataclass(frozen=True)
class NgsimOptions:
    """``grip prepare ngsim``'s options (``prep.ngsim.Options``)."""

    #: None: from the header's unit suffix, else feet for raw text, else feet only when the
    #: checks show feet (an error otherwise).
    units: str | None = field(default=None, metadata={
        "choices": ["ft", "m"],
        "help": "position units where the header has no (m)/(ft) suffix (default: feet for "
        "raw 18-column text; for a header without a suffix, feet only when the lane geometry "
        "shows feet, else an error asking for --units)"})
    stride_s: float = field(default=5.0, metadata={
        "help": "seconds between window starts (a multiple of 0.2)"})

    def __post_init__(self) -> None:
        if self.units is not None and self.units not in ("ft", "m"):
            raise PrepareError(None, f"--units must be ft or m, got {self.units!r}")
        steps = self.stride_s / NGSIM_DT_SECONDS
        if not (math.isfinite(steps) and steps >= 1 - 1e-9 and abs(steps - round(steps)) < 1e-6):
            raise PrepareError(
                None, f"--stride_s must be a positive multiple of {NGSIM_DT_SECONDS} s, got "
                f"{self.stride_s}",
            )

    @property
    def stride_steps(self) -> int:
        return round(self.stride_s / NGSIM_DT_SECONDS)


# ------------------------------------------------------------------ grip prepare table
def _help(text: str) -> dict[str, str]:
    return {"help": text}


_COLUMN = "column: a header name, or a 0-based index in text files"


@dataclass(frozen=True)
class TableOptions:
    """``grip prepare table``'s options (``prep.table.Options``). The required ones come
    first (a dataclass's rule), so the flags are in this order, not by topic."""

    name: str = field(metadata=_help("dataset name (the output folder)"))
    frame: str | int = field(metadata=_help("frame " + _COLUMN))
    agent: str | int = field(metadata=_help("agent " + _COLUMN))
    x: str | int = field(metadata=_help("x " + _COLUMN))
    y: str | int = field(metadata=_help("y " + _COLUMN))
    units: str = field(metadata={"choices": ["m", "ft"], "help": "position units"})
    dt: float = field(metadata=_help("seconds per time step"))
    history: int = field(metadata=_help("observed steps"))
    future: int = field(metadata=_help("predicted steps"))
    type: str | int | None = field(default=None, metadata=_help(
        "agent type column (integers); default --default_type"))
    frame_step: int | None = field(default=None, metadata=_help(
        "frame-id increment per time step (default: the most common one of each file); "
        "given, rows off that grid are dropped (downsampling)"))
    split: TableSplit = field(default="time", metadata=_help(
        "time: per source by frame range; leave-one-out: --test_source is the test split"))
    test_source: str | None = field(default=None, metadata=_help(
        "with leave-one-out: the source (file stem) to test on"))
    val_frac: float = field(default=0.1, metadata=_help(
        "the fraction of each source's frame range for val (after train; with "
        "leave-one-out: the end of every source but --test_source)"))
    test_frac: float = field(default=0.25, metadata=_help(
        "with time: the fraction of each source's frame range for test (its end)"))
    stride: int = field(default=1, metadata=_help("steps between window starts"))
    default_type: int = field(default=1, metadata=_help(
        "agent type without --type (1 vehicle, 3 pedestrian, ...)"))
    resample_dt: float | None = field(default=None, metadata=_help(
        "seconds per step of the output: each track linearly interpolated onto that grid "
        "(ETH/UCY's 0.4 s -> ApolloScape's 0.5 s); --history, --future and --stride then "
        "count the new steps"))

    def __post_init__(self) -> None:
        name = self.name
        if not name or name in (".", "..") or "/" in name or "\\" in name:
            raise PrepareError(None, f"--name must be a plain folder name, got {name!r}")
        if self.units not in ("m", "ft"):  # as columns.unit_factor says it
            raise PrepareError(None, f"--units must be m or ft, got {self.units!r}")
        if not (self.dt > 0 and math.isfinite(self.dt)):
            raise PrepareError(None, f"--dt must be > 0 seconds, got {self.dt}")
        r = self.resample_dt
        if r is not None and not (r > 0 and math.isfinite(r)):
            raise PrepareError(None, f"--resample_dt must be > 0 seconds, got {r}")
        for opt in ("history", "future", "stride"):
            if getattr(self, opt) < 1:
                raise PrepareError(None, f"--{opt} must be >= 1, got {getattr(self, opt)}")
        if self.frame_step is not None and self.frame_step < 1:
            raise PrepareError(None, f"--frame_step must be >= 1, got {self.frame_step}")
        if not -128 <= self.default_type <= 127:
            raise PrepareError(None, f"--default_type must fit int8, got {self.default_type}")
        if self.split not in ("time", "leave-one-out"):
            raise PrepareError(None, f"--split must be time or leave-one-out, got {self.split!r}")
        for opt in ("val_frac", "test_frac"):
            v = getattr(self, opt)
            if not 0.0 <= v < 1.0:
                raise PrepareError(None, f"--{opt} must be in [0, 1), got {v}")
        if self.split == "time" and self.val_frac + self.test_frac >= 1.0:
            raise PrepareError(None, "--val_frac + --test_frac must be < 1 (train would be empty)")
        if self.split == "leave-one-out" and not self.test_source:
            raise PrepareError(None, "--split leave-one-out needs --test_source NAME")
