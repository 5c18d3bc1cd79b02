"""An ensemble of trained models: their forecasts averaged, as one ``Predictor``.

Models trained on different seeds or validation folds (``grip fit --folds``) err
differently; the mean of their forecasts is usually better than any one of them.
``grip evaluate`` / ``grip predict`` with ``--ckpt`` given more than once score or write it.
The members must share what the forecast is built on: the graph options of training, the
history and the horizon.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from torch import Tensor, nn

from grip_lightning.deploy.errors import ModelError

if TYPE_CHECKING:
    from grip_lightning.deploy.predictor import Predictor


def _on_every_member(name: str, reduce: Callable[[list[Any]], Any], doc: str) -> property:
    """A switch of the GRIP++ members (``eval_rotations``, ``eval_mirror``): set on all of
    them, read as ``reduce`` of theirs; absent (``hasattr`` false) unless every member has
    it, so the CLI refuses it for an ensemble with a baseline or an exported file in it."""

    def get(self: EnsembleNet) -> Any:
        values = [getattr(n, name, None) for n in self.nets]
        if None in values:
            raise AttributeError(f"{name}: not every member is a GRIP++ net")
        return reduce(values)

    def put(self: EnsembleNet, value: Any) -> None:
        for n in self.nets:
            setattr(n, name, value)

    return property(get, put, doc=doc)


class EnsembleNet(nn.Module):
    """The mean of ``nets``' forecasts, with the shared forward signature. Each member reads
    its own extra inputs (``extra_inputs`` is their union)."""

    def __init__(self, nets: Sequence[nn.Module]) -> None:
        super().__init__()
        if len(nets) < 2:
            raise ValueError(f"an ensemble needs two or more nets, got {len(nets)}")
        self.nets = nn.ModuleList(nets)
        # the first member that records them (an exported file's may not)
        self.history = next((n.history for n in nets if getattr(n, "history", None)), None)
        self.future = next((n.future for n in nets if getattr(n, "future", None)), None)
        self.extra_inputs = tuple(dict.fromkeys(
            name for n in nets for name in getattr(n, "extra_inputs", ())))

    eval_rotations = _on_every_member("eval_rotations", max, "The members' eval-time turns.")
    eval_mirror = _on_every_member("eval_mirror", any, "Whether the members also average "
                                   "over mirror images.")

    @property
    def cpu_only(self) -> bool:
        """Whether a member runs on the CPU only (an exported file): ``Predictor.to``."""
        return any(getattr(n, "cpu_only", False) for n in self.nets)

    def forward(self, hist_pos: Tensor, hist_valid: Tensor, adjacency: Tensor,
                agent_mask: Tensor, **extra: Tensor) -> Tensor:
        total = None
        for n in self.nets:
            mine = {k: extra[k] for k in getattr(n, "extra_inputs", ())}
            out = n(hist_pos, hist_valid, adjacency, agent_mask, **mine)
            total = out if total is None else total + out
        return total / len(self.nets)


def ensemble(members: Sequence[Predictor]) -> Predictor:
    """One ``Predictor`` averaging ``members``' forecasts; ``ModelError`` where they do not
    share the graph options, the history or the horizon (naming the member that differs)."""
    from grip_lightning.deploy.predictor import Predictor

    first = members[0]
    for m in members[1:]:
        if m.graph != first.graph:
            diff = [f"{k} {getattr(first.graph, k)!r} vs {getattr(m.graph, k)!r}"
                    for k in first.graph.__dataclass_fields__
                    if getattr(first.graph, k) != getattr(m.graph, k)]
            raise ModelError(f"{m.source}: trained with other graph options than "
                             f"{first.source} ({', '.join(diff)}); an ensemble needs one graph")
        for what in ("history", "future"):
            a, b = getattr(first.net, what, None), getattr(m.net, what, None)
            if a is not None and b is not None and a != b:  # None: not recorded
                raise ModelError(f"{m.source}: {what} {b} vs {a} of {first.source}; an "
                                 "ensemble's members forecast the same steps")
    net = EnsembleNet([m.net for m in members])
    names = ", ".join(m.name for m in members)
    return Predictor(net, first.graph, name=f"ensemble of {len(members)} ({names})",
                     source=" + ".join(m.source for m in members))
