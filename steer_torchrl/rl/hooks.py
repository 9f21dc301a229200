"""Where a user extends stage 5's loop: hooks, as Stable-Baselines3's callbacks and TorchRL's
``Trainer`` hooks are, without copying the loop.

A hook is an object with any of the methods of :class:`LoopHook` (subclass it and override
what you need). The loop (:func:`steer_torchrl.rl.rl`) calls them in the learner's process:

* ``on_start(loop)``: once, before the first batch (and before a resume gives back the
  hooks' state), with :class:`Loop`: the run's networks (``q``, ``policy``, ``reward``,
  ``safety``), ``optimizer``, ``memory`` (the replay), ``cfg`` and ``out_dir``. Keep what
  you need, as an SB3 callback keeps ``self.model``.
* ``on_batch(batch, frames)``: each collected batch, after R(s) is written into it
  (``("next", "reward")``) and it is in the replay; ``frames`` counts it.
* ``on_loss(sample, loss, evaluating) -> loss``: each update, with the replay sample and
  the loss about to be minimised (TD, plus the margin during policy evaluation); return it,
  or it plus a term of your own (an auxiliary loss, DQfD's supervised margin after the
  hand-off, a regulariser). ``evaluating``: still in the policy-evaluation phase.
* ``on_epoch(row)``: each epoch's metrics row before it is written; keys added to it go into
  ``metrics.csv``, ``rl_curves``' input and the run's logger (add the same keys every epoch).
* ``on_end(result)``: once, with what :func:`~steer_torchrl.rl.rl` returns.
* ``state_dict()`` / ``load_state_dict(state)``: saved in ``checkpoint.pt`` and given back
  on resume, so that a resumed run's hook goes on where it was.

From a recipe, each hook is a Hydra-instantiable mapping, as ``env.extra_transforms`` are::

    steer-torchrl run quickstart 'rl.hooks=[{_target_: my_pkg.MyHook, scale: 0.1}]'

and from ``steer-torchrl rl``, ``--hook my_pkg.MyHook`` (no arguments). In Python, pass the
objects: ``rl(cfg, out, ..., hooks=[MyHook()])``. With ``rl.parallel_arms > 1`` each arm runs
in its own process: hooks come from ``rl.hooks`` there (specs, which pickle), one per arm.

Examples:
    >>> class CountUpdates(LoopHook):
    ...     def __init__(self):
    ...         self.n = 0
    ...     def on_loss(self, sample, loss, evaluating):
    ...         self.n += 1
    ...         return loss
    ...     def on_epoch(self, row):
    ...         row["hook_updates"] = self.n
    >>> hooks = make_hooks([CountUpdates(), {"_target_": "steer_torchrl.rl.hooks.LoopHook"}])
    >>> hooks.on_epoch(row := {}) or row
    {'hook_updates': 0}
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn

__all__ = ["Hooks", "Loop", "LoopHook", "check_hook_specs", "make_hooks"]


@dataclasses.dataclass
class Loop:
    """What a hook's ``on_start`` is given: the run's parts, live (not copies)."""

    cfg: Any
    out_dir: Path
    q: nn.Module
    policy: nn.Module | None
    reward: nn.Module
    safety: nn.Module | None
    optimizer: torch.optim.Optimizer
    memory: Any


class LoopHook:
    """A hook that does nothing: subclass it and override the calls you need (module doc)."""

    def on_start(self, loop: Loop) -> None:
        """The run's parts, once, before the first batch."""

    def on_batch(self, batch: TensorDictBase, frames: int) -> None:
        """A collected batch (R written, in the replay); ``frames``: the run's frames so far."""

    def on_loss(self, sample: TensorDictBase, loss: torch.Tensor, evaluating: bool) -> torch.Tensor:
        """The loss of one update, before ``backward``: return it, or it plus your term."""
        return loss

    def on_epoch(self, row: dict[str, Any]) -> None:
        """An epoch's metrics row, before it is written: add keys to log them."""

    def on_end(self, result: dict[str, Any]) -> None:
        """The run's result (what ``rl`` returns), once, after ``q.pt`` is written."""

    def state_dict(self) -> dict[str, Any]:
        """What a resumed run needs of this hook (saved in ``checkpoint.pt``)."""
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Given back what :meth:`state_dict` saved, on resume."""


class Hooks(LoopHook):
    """Several hooks called in order (each ``on_loss`` gets the previous one's loss)."""

    def __init__(self, hooks: Sequence[Any] = ()) -> None:
        self.hooks = list(hooks)

    def _each(self, name: str):
        return [getattr(h, name) for h in self.hooks if callable(getattr(h, name, None))]

    def on_start(self, loop):
        for call in self._each("on_start"):
            call(loop)

    def on_batch(self, batch, frames):
        for call in self._each("on_batch"):
            call(batch, frames)

    def on_loss(self, sample, loss, evaluating):
        for call in self._each("on_loss"):
            loss = call(sample, loss, evaluating)
            if not isinstance(loss, torch.Tensor):
                raise TypeError(f"{call.__qualname__} returned {type(loss).__name__}, not the loss")
        return loss

    def on_epoch(self, row):
        for call in self._each("on_epoch"):
            call(row)

    def on_end(self, result):
        for call in self._each("on_end"):
            call(result)

    def state_dict(self):
        return {"hooks": [h.state_dict() if hasattr(h, "state_dict") else {} for h in self.hooks]}

    def load_state_dict(self, state):
        saved = state.get("hooks", [])
        if len(saved) != len(self.hooks):
            raise ValueError(
                f"the checkpoint holds {len(saved)} hooks' state, this run has {len(self.hooks)}: "
                "resume with the same rl.hooks, or use another --out"
            )
        for hook, part in zip(self.hooks, saved, strict=True):
            if hasattr(hook, "load_state_dict"):
                hook.load_state_dict(part)


def _locate(path: str) -> Any:
    """The object at dotted ``path`` (a module, then attributes), as Hydra's ``_target_``
    finds it; ``ImportError`` in one line where it is not there."""
    parts = path.split(".")
    for i in range(len(parts), 0, -1):
        name = ".".join(parts[:i])
        try:
            obj = importlib.import_module(name)
            break
        except ModuleNotFoundError as err:
            if err.name != name and not name.startswith(f"{err.name}."):
                raise ImportError(f"importing {name} failed: {err}") from None
    else:
        raise ImportError(f"no module named {parts[0]!r}")
    for attr in parts[i:]:
        if not hasattr(obj, attr):
            raise ImportError(f"{obj.__name__} has no {attr!r}")
        obj = getattr(obj, attr)
    return obj


def check_hook_specs(specs: Sequence[Any]) -> None:
    """Raise ``ValueError`` for a hook spec without ``_target_``, or whose class cannot be
    imported: ``rl.hooks`` is checked when the recipe loads, not when stage 5 starts."""
    for spec in specs:
        if not isinstance(spec, Mapping):
            continue
        if "_target_" not in spec:
            raise ValueError(f"rl.hooks entry {dict(spec)} needs a _target_ (a class path)")
        try:
            _locate(str(spec["_target_"]))
        except ImportError as err:
            raise ValueError(f"rl.hooks: cannot import {spec['_target_']!r} ({err})") from None


def make_hooks(hooks: Sequence[Any] = ()) -> Hooks:
    """:class:`Hooks` of ``hooks``: objects as they are, mappings built by Hydra
    (``{"_target_": "my_pkg.MyHook", ...kwargs}``); a wrong target is a one-line error."""
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    built = []
    for spec in hooks:
        if isinstance(spec, Mapping):
            if "_target_" not in spec:
                raise KeyError(f"rl.hooks entry {dict(spec)} needs a _target_ (a class path)")
            try:
                spec = instantiate(dict(spec))
            except InstantiationException as err:
                first = str(err).strip().splitlines()[0]
                raise ValueError(f"cannot build hook {spec['_target_']!r}: {first}") from None
        built.append(spec)
    return Hooks(built)
