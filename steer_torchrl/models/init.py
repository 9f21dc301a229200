"""Initialising one network from another, as the paper chains them.

Stage 1's encoder F0 initialises P's convolutions; P initialises R, S and Q. For Q the paper
copies everything but the last layer, which it draws from U[-1e-3, 1e-3] ("IL initialisation";
the paper's text prints the upper bound as ``1 \\times 10^{3}``, an evident typo for 1e-3), then
runs a policy-evaluation phase in which P drives and only Q's last two FC layers learn.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import nn

from steer_torchrl.models.cnn import PaperCNN

__all__ = [
    "POLICY_EVALUATION_LAYERS",
    "TRUNK_LAYERS",
    "freeze_all_but",
    "init_from",
    "init_q_from_policy",
    "policy_evaluation_parameters",
]

#: Layers that make the 100-d trunk; what P passes on to R, S and Q.
TRUNK_LAYERS: tuple[str, ...] = ("features", "fc")
#: The last two FC layers: the only ones that learn during policy evaluation.
POLICY_EVALUATION_LAYERS: tuple[str, ...] = ("fc", "head")


def _matches(name: str, prefixes: Iterable[str]) -> bool:
    # A prefix names a submodule or a parameter: "fc" matches "fc.weight", not "fc2.weight".
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def init_from(dst: nn.Module, src: nn.Module, layers: Iterable[str] = TRUNK_LAYERS) -> list[str]:
    """Copy the parameters under ``layers`` from ``src`` into ``dst``; touch nothing else.

    Args:
        dst: network to initialise, e.g. a ``PaperCNN(head="q")``.
        src: network to copy from: a ``PaperCNN`` or anything with the same parameter names
            under ``layers``, e.g. a :class:`ConvAutoencoder` (which has ``features``).
        layers: submodule or parameter names, e.g. ``("features", "fc")`` or
            ``("features.conv1",)``.

    Returns:
        The names of the copied parameters, in ``dst``'s order.

    Raises:
        KeyError: a layer names no parameter of ``dst`` or a copied one is missing in ``src``.
        ValueError: a copied parameter's shape differs between ``src`` and ``dst``.

    Examples:
        >>> p, r = PaperCNN(head="policy"), PaperCNN(head="reward")
        >>> init_from(r, p)[-2:]
        ['fc.weight', 'fc.bias']
    """
    layers = tuple(layers)
    src_params = dict(src.named_parameters())
    selected = [(n, p) for n, p in dst.named_parameters() if _matches(n, layers)]
    # Validate everything before copying anything, so an error leaves ``dst`` untouched.
    unused = [layer for layer in layers if not any(_matches(n, (layer,)) for n, _ in selected)]
    if unused:
        raise KeyError(f"layers {unused} name no parameter of {type(dst).__name__}")
    for name, param in selected:
        if name not in src_params:
            raise KeyError(
                f"{name!r} is not a parameter of the source {type(src).__name__}; "
                f"it has {sorted(src_params)}. Pass layers= the source has."
            )
        if src_params[name].shape != param.shape:
            raise ValueError(
                f"{name}: source shape {tuple(src_params[name].shape)} != destination "
                f"{tuple(param.shape)}; were both built from the same CNNConfig?"
            )
    with torch.no_grad():
        for name, param in selected:
            param.copy_(src_params[name])
    return [name for name, _ in selected]


def init_q_from_policy(
    q: PaperCNN,
    policy: PaperCNN,
    bound: float = 1e-3,
    generator: torch.Generator | None = None,
) -> list[str]:
    """The paper's IL initialisation: Q copies P's trunk, its head is drawn from U[-b, b].

    Small head weights make Q(s, .) start near 0, on the scale of TD targets built from
    R in [-1, 1] with gamma = 0.9, while keeping P's informative 100-d representation.

    Args:
        q: the Q-network (``PaperCNN(head="q")``), modified in place.
        policy: the trained policy network P.
        bound: half-width of the uniform draw for the head's weight and bias (paper: 1e-3).
        generator: random generator for the draw (default: torch's global one).

    Returns:
        The names of the parameters copied from P (the head's are drawn, not copied).

    Examples:
        >>> q, p = PaperCNN(head="q"), PaperCNN(head="policy")
        >>> _ = init_q_from_policy(q, p)
        >>> bool(q.head.weight.abs().max() <= 1e-3)
        True
    """
    copied = init_from(q, policy, TRUNK_LAYERS)
    with torch.no_grad():
        for p in q.head.parameters():
            p.uniform_(-bound, bound, generator=generator)
    return copied


def policy_evaluation_parameters(q: PaperCNN) -> list[nn.Parameter]:
    """Parameters of Q's last two FC layers (FC100 and head): all that learns in policy evaluation.

    Give these to the optimiser and :func:`freeze_all_but` the rest, so backward also stops at
    FC100 instead of running through the convolutions.

    Examples:
        >>> [tuple(p.shape) for p in policy_evaluation_parameters(PaperCNN(head="q"))]
        [(100, 864), (100,), (3, 100), (3,)]
    """
    return [p for n, p in q.named_parameters() if _matches(n, POLICY_EVALUATION_LAYERS)]


def freeze_all_but(module: nn.Module, names: Iterable[str]) -> list[str]:
    """Make only the parameters under ``names`` trainable (``requires_grad``); freeze the rest.

    ``freeze_all_but(m, ())`` freezes everything; ``m.requires_grad_(True)`` undoes it all.

    Args:
        module: network to (un)freeze in place.
        names: submodule or parameter names that stay trainable, e.g. ``("fc", "head")``.

    Returns:
        The names of the trainable parameters.

    Raises:
        KeyError: a name matches no parameter (a typo would otherwise freeze everything).

    Examples:
        >>> q = PaperCNN(head="q")
        >>> freeze_all_but(q, ("fc", "head"))
        ['fc.weight', 'fc.bias', 'head.weight', 'head.bias']
        >>> q.features.conv1.weight.requires_grad
        False
    """
    names = tuple(names)
    params = list(module.named_parameters())
    # Check before touching anything, so a typo leaves the module as it was.
    unused = [x for x in names if not any(_matches(n, (x,)) for n, _ in params)]
    if unused:
        raise KeyError(f"{unused} name no parameter of {type(module).__name__}")
    trainable: list[str] = []
    for n, p in params:
        keep = _matches(n, names)
        p.requires_grad_(keep)
        if keep:
            trainable.append(n)
    return trainable
