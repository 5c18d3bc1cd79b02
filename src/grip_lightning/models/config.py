"""Each net's settings as one frozen dataclass: the one home of a setting's name, type,
default, help text and validation (nanoGPT's config object; like ``data.graph.GraphConfig``).

A net declares ``@configured_by(ItsConfig)`` and takes ``__init__(config=None, /,
**settings)``: a config object, keyword settings on top of it, or both. The decorator gives
``__init__`` the flat signature of the config's fields, so LightningCLI (jsonargparse) offers
and checks the same flat keys users type today (``--model.net.init_args.r 60``), and appends
the fields' help to the class docstring's ``Args:``, which jsonargparse prints in ``--help``.
Checkpoints keep the settings as a plain dict (``net.init_args``, ``models.registry``), and
export metadata, the inference path and docs read ``net.config``.

A field's help lives in ``setting(default, "help")``; validation in the config's
``__post_init__`` (``ValueError`` naming the key), so a bad value is refused whether it
comes from a YAML file, the command line or Python.
"""

from __future__ import annotations

import difflib
import inspect
import math
import typing
from collections.abc import Callable
from dataclasses import MISSING, asdict, dataclass, field, fields, replace
from typing import Any, TypeVar

C = TypeVar("C", bound="NetConfig")
N = TypeVar("N", bound=type)


def setting(default: Any, help: str) -> Any:  # noqa: A002 (the dataclass-field spelling)
    """A config field with its default and its one-line help (the ``--help`` text)."""
    return field(default=default, metadata={"help": help})


@dataclass(frozen=True)
class NetConfig:
    """Base of the nets' configs: plain-data round trips and checked overrides."""

    def as_dict(self) -> dict[str, Any]:
        """Plain data in field order (what a checkpoint and export metadata store)."""
        return asdict(self)

    @classmethod
    def build(cls: type[C], config: C | None = None, /, **settings: Any) -> C:
        """``config`` (default: the defaults) with ``settings`` on top; an unknown key is a
        ``ValueError`` naming the closest known one."""
        if config is not None and not isinstance(config, cls):
            raise ValueError(f"expected a {cls.__name__}, got {type(config).__name__}")
        names = [f.name for f in fields(cls)]
        for key in settings:
            if key not in names:
                close = difflib.get_close_matches(key, names, n=1)
                hint = f" (did you mean {close[0]}?)" if close else ""
                raise ValueError(f"{cls.__name__} has no setting {key!r}{hint}")
        return replace(config, **settings) if config is not None else cls(**settings)

    @classmethod
    def help(cls) -> dict[str, str]:
        """Field name -> its help text, in field order."""
        return {f.name: f.metadata.get("help", "") for f in fields(cls)}


def check_at_least(config: NetConfig, low: int, *names: str) -> None:
    """``ValueError`` unless each named integer field is an int >= ``low``."""
    for name in names:
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")


def check_positive(config: NetConfig, *names: str) -> None:
    """``ValueError`` unless each named field is a finite number > 0."""
    for name in names:
        value = getattr(config, name)
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be > 0, got {value!r}")


def check_choice(config: NetConfig, name: str, choices: tuple[Any, ...]) -> None:
    """``ValueError`` unless the named field is one of ``choices``."""
    value = getattr(config, name)
    if value not in choices:
        listed = " or ".join(repr(c) for c in choices)
        raise ValueError(f"{name} must be {listed}, got {value!r}")


def configured_by(config_cls: type[NetConfig]) -> Callable[[N], N]:
    """Class decorator: ``cls.__init__`` gets the config's fields as its (keyword) signature
    and ``cls.__doc__`` their help under ``Args:``; ``cls.Config`` is the config class."""
    hints = typing.get_type_hints(config_cls)
    params = [inspect.Parameter("self", inspect.Parameter.POSITIONAL_OR_KEYWORD)]
    for f in fields(config_cls):
        default = f.default if f.default is not MISSING else inspect.Parameter.empty
        params.append(inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY,
                                        default=default, annotation=hints[f.name]))
    args = "\n".join(f"    {name}: {text}" for name, text in config_cls.help().items())

    def decorate(cls: N) -> N:
        init = cls.__init__
        signature = inspect.Signature(params, return_annotation=None)
        init.__signature__ = signature  # type: ignore[attr-defined]
        doc = inspect.cleandoc(cls.__doc__ or "")
        cls.__doc__ = (f"{doc}\n\nSettings: ``{config_cls.__name__}`` (a config object, "
                       f"keywords on top, or both).\n\nArgs:\n{args}\n")
        cls.Config = config_cls  # type: ignore[attr-defined]
        return cls

    return decorate
