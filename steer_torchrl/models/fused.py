"""Several of the paper's networks evaluated on one observation in one pass (the decision path).

At a decision the agent needs S(s) and Q(s) (and P(s) when the safety module takes over), all
:class:`PaperCNN` of one architecture on the same input. Run one after the other, each network
reads the 6x144x192 input and pays conv1 (the biggest layer, memory-bound: 0.85 ms at batch 1
on one core) on its own. Here conv1's weights of all networks are concatenated into one
convolution with ``k x 6`` output channels, which costs what one does (0.87 ms for 12
channels), and one pool serves them all; conv2..head then run per network (they are small and
a grouped convolution was 4x slower than separate ones). Measured by
``tools/bench_decision.py``.

The weights are read from the networks at every call (the concatenation costs microseconds),
so a network that learns (Q) is always up to date and nothing has to be synchronised.
:meth:`FusedCNNs.first` and :meth:`FusedCNNs.tail` split the pass, so a network needed only
sometimes (P, when the safety module takes over) shares conv1 (18 channels cost what 6 do)
and runs its remaining layers only on the states that need it.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F

from steer_torchrl.models.cnn import Head, PaperCNN

__all__ = ["FusedCNNs"]


class FusedCNNs(nn.Module):
    """``(net(x) for net in nets)`` for :class:`PaperCNN` s of one trunk shape, conv1 shared.

    Outputs are exactly each network's ``forward`` (tanh for reward/safety heads, dropout as
    the network's mode says); the networks are held by reference, not copied.

    Args:
        nets: networks with equal ``in_channels``, ``kernel_size`` and ``pool_size``.

    Examples:
        >>> import torch
        >>> from steer_torchrl.models import FusedCNNs, PaperCNN
        >>> s, q = PaperCNN(head="safety").eval(), PaperCNN(head="q").eval()
        >>> x = torch.rand(1, 6, 144, 192)
        >>> score, values = FusedCNNs([s, q])(x)
        >>> torch.allclose(score, s(x)) and torch.allclose(values, q(x))
        True
    """

    def __init__(self, nets: Sequence[PaperCNN]) -> None:
        super().__init__()
        if not nets:
            raise ValueError("FusedCNNs needs at least one network")
        first = nets[0].cfg
        for net in nets:
            c = net.cfg
            if (c.in_channels, c.kernel_size, c.pool_size) != (
                first.in_channels,
                first.kernel_size,
                first.pool_size,
            ):
                raise ValueError(f"networks differ in their first layer: {c} vs {first}")
        self.nets = nn.ModuleList(nets)

    def first(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Size]:
        """conv1 + ReLU + pool1 of every network at once: ``(features, batch shape)``.

        ``features`` is ``[B, sum of conv1 channels, h, w]``; :meth:`tail` takes it on.
        """
        flat, batch = self.nets[0]._flatten_batch(x)
        convs = [net.features.conv1 for net in self.nets]
        weight = torch.cat([c.weight for c in convs])
        bias = torch.cat([c.bias for c in convs])
        return self.nets[0].features.pool1(torch.relu(F.conv2d(flat, weight, bias))), batch

    def tail(self, i: int, z: torch.Tensor, batch: torch.Size | None = None) -> torch.Tensor:
        """Network ``i``'s output from :meth:`first`'s features (any subset of its rows)."""
        net = self.nets[i]
        start = sum(n.features.conv1.out_channels for n in self.nets[:i])
        h = z[:, start : start + net.features.conv1.out_channels]
        for layer in list(net.features.children())[3:]:  # conv2 onwards
            h = layer(h)
        out = net.head(net.dropout(torch.relu(net.fc(h.flatten(1)))))
        if net.head_type in (Head.REWARD, Head.SAFETY):
            out = torch.tanh(out)
        return out if batch is None else out.reshape(*batch, out.shape[-1])

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        z, batch = self.first(x)
        return tuple(self.tail(i, z, batch) for i in range(len(self.nets)))
