"""The nets grip trains, by name, and their description as plain data (what a checkpoint
stores in ``hyper_parameters["net"]``), without Lightning: a deployed model is rebuilt from
here.

A checkpoint or config names the class to build. Only grip's own nets (:data:`NETS`) are
built, and the name is checked against that list *before* anything is imported: importing
an arbitrary module runs its code, and a weights-only load alone would still let a file name
any callable (``subprocess.run``) to be called with its ``init_args``.
"""

from __future__ import annotations

import inspect
from typing import Any

from torch import nn

from grip_lightning.models.authors_grip import AuthorsGRIP
from grip_lightning.models.baselines import ConstantVelocity
from grip_lightning.models.cslstm import CSLSTM
from grip_lightning.models.grip_pp import GripPP
from grip_lightning.models.vlstm import VLSTM

#: registry name -> net class (``grip predict --model NAME`` takes the parameter-free ones)
MODELS: dict[str, type[nn.Module]] = {
    "grip_pp": GripPP,
    "constant_velocity": ConstantVelocity,
    "vlstm": VLSTM,
    "cslstm": CSLSTM,
    "authors_grip": AuthorsGRIP,
}


def _names(cls: type) -> tuple[str, ...]:
    return (cls.__name__, f"grip_lightning.models.{cls.__name__}",
            f"{cls.__module__}.{cls.__qualname__}")


#: every spelling of a net's class path -> the class
NETS: dict[str, type[nn.Module]] = {n: cls for cls in MODELS.values() for n in _names(cls)}


def net_class(class_path: Any) -> type[nn.Module]:
    """The net class ``class_path`` names; ``ValueError`` for anything that is not one of
    grip's nets (nothing is imported to find out)."""
    cls = NETS.get(class_path) if isinstance(class_path, str) else None
    if cls is None:
        known = ", ".join(f"grip_lightning.models.{c.__name__}" for c in MODELS.values())
        raise ValueError(f"net class_path {class_path!r} is not one of grip's nets "
                         f"(expected one of {known})")
    return cls


def net_config(net: nn.Module) -> dict[str, Any]:
    """Plain-data description of ``net``: its class path and constructor arguments.

    Networks record their arguments in ``init_args`` (see ``grip_lightning.models``); the
    signature's defaults fill anything missing.
    """
    cls = type(net)
    recorded = dict(getattr(net, "init_args", {}))
    args: dict[str, Any] = {}
    for name, p in inspect.signature(cls.__init__).parameters.items():
        if name == "self" or p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            continue
        if name in recorded:
            args[name] = recorded[name]
        elif p.default is not inspect.Parameter.empty:
            args[name] = p.default
    return {"class_path": f"{cls.__module__}.{cls.__qualname__}", "init_args": args}


def plain(value: Any) -> Any:
    """jsonargparse Namespaces / nested configs -> plain dicts (weights-only loadable)."""
    if hasattr(value, "as_dict"):
        value = value.as_dict()
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    return value


def build_net(config: dict[str, Any]) -> nn.Module:
    """Inverse of :func:`net_config`, for grip's nets only (:func:`net_class`)."""
    if not isinstance(config, dict):
        raise ValueError(f"net: expected a mapping with class_path and init_args, got "
                         f"{type(config).__name__}")
    init = config.get("init_args") or {}
    if not isinstance(init, dict):
        raise ValueError(f"net init_args: expected a mapping, got {type(init).__name__}")
    return net_class(config.get("class_path"))(**init)


def net_from_checkpoint(ckpt: dict[str, Any]) -> nn.Module:
    """The trained net of a ``grip fit`` checkpoint (already loaded weights-only): built
    from its hyperparameters, every weight loaded. A missing or extra tensor is a corrupt or
    foreign file, never a model that runs with a freshly initialised layer."""
    net = build_net(dict(ckpt["hyper_parameters"])["net"])
    state = ckpt["state_dict"]
    weights = {k[len("net."):]: v for k, v in state.items() if k.startswith("net.")}
    found = net.load_state_dict(weights, strict=False)
    # named as the checkpoint names them (``net.<layer>``)
    extra = [k for k in state if not k.startswith("net.")] + [
        f"net.{k}" for k in found.unexpected_keys]
    missing = [f"net.{k}" for k in found.missing_keys]
    for what, keys in (("missing weights", missing),
                       ("weights of no layer of this model", extra)):
        if keys:
            more = f" and {len(keys) - 3} more" if len(keys) > 3 else ""
            raise ValueError(f"{what}: {', '.join(keys[:3])}{more}")
    return net
