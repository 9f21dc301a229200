"""Several of the paper's networks evaluated on one observation in one pass (the decision path).

At a decision the agent needs S(s) and Q(s) (and P(s) when the safety module takes over), all
:class:`PaperCNN` of one architecture on the same input. Run one after the other, each network
reads the 6x144x192 input and pays conv1 (the biggest layer, memory-bound) on its own. Here
conv1's weights of all networks are concatenated into one convolution with ``k x 6`` output
channels, which costs what one does, and one pool serves them all. conv2..conv4 then run as
one convolution per layer too, with a block-diagonal weight (network i's input channels feed
only network i's outputs): oneDNN's dense kernels for so few channels cost about the same for
the zeros, so S and Q's conv2..conv4 cost less than running them one after the other (a
*grouped* convolution, the textbook way, was slower than separate ones). FC100 and the heads
run per network. Measured by ``tools/bench_decision.py`` (``BENCHMARKS.md``, "What made
the decision fast").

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

from steer_torchrl.models.cnn import (
    PaperCNN,
    channels_last_like,
    conv_autocast,
    network_input,
    run_layers,
)

__all__ = ["FusedCNNs"]


class FusedCNNs(nn.Module):
    """``(net(x) for net in nets)`` for :class:`PaperCNN` s of one trunk shape, conv1 shared.

    Outputs are exactly each network's ``forward`` (tanh for reward/safety heads, dropout as
    the network's mode says); the networks are held by reference, not copied.

    Args:
        nets: networks with equal ``in_channels``, ``kernel_size``, ``pool_size`` and
            ``conv_dtype`` (the stack runs in that precision, as each network's would).
        tap: if > 0, :meth:`forward` also returns the first network's features after that
            many conv blocks (``PaperCNN.features_at``): the frozen trunk of stage 5's fast
            path, read off the fused pass at no extra cost.

    Examples:
        >>> import torch
        >>> from steer_torchrl.models import FusedCNNs, PaperCNN
        >>> s, q = PaperCNN(head="safety").eval(), PaperCNN(head="q").eval()
        >>> x = torch.rand(1, 6, 144, 192)
        >>> score, values = FusedCNNs([s, q])(x)
        >>> torch.allclose(score, s(x)) and torch.allclose(values, q(x))
        True
    """

    def __init__(self, nets: Sequence[PaperCNN], tap: int = 0) -> None:
        super().__init__()
        self.tap = int(tap)
        if not nets:
            raise ValueError("FusedCNNs needs at least one network")
        first = nets[0].cfg
        for net in nets:
            c = net.cfg
            if (c.in_channels, c.kernel_size, c.pool_size, c.conv_dtype) != (
                first.in_channels,
                first.kernel_size,
                first.pool_size,
                first.conv_dtype,
            ):
                raise ValueError(
                    f"networks differ in their first layer or conv_dtype: {c} vs {first}"
                )
        self.nets = nn.ModuleList(nets)

    def first(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Size]:
        """conv1 + ReLU + pool1 of every network at once: ``(features, batch shape)``.

        ``features`` is ``[B, sum of conv1 channels, h, w]``; :meth:`tail` takes it on.
        """
        flat, batch = self.nets[0]._flatten_batch(x)
        convs = [net.features.conv1 for net in self.nets]
        first = convs[0].weight
        weight = channels_last_like(torch.cat([c.weight for c in convs]), first)
        bias = torch.cat([c.bias for c in convs])
        flat = network_input(channels_last_like(flat, first), self.nets[0].cfg)  # NHWC as uint8
        with conv_autocast(self.nets[0].cfg, flat):
            z = run_layers(
                list(self.nets[0].features)[:3], flat, lambda j, c, h: F.conv2d(h, weight, bias)
            )
        return z, batch

    def tail(self, i: int, z: torch.Tensor, batch: torch.Size | None = None) -> torch.Tensor:
        """Network ``i``'s output from :meth:`first`'s features (any subset of its rows)."""
        net = self.nets[i]
        start = sum(n.features.conv1.out_channels for n in self.nets[:i])
        h = z[:, start : start + net.features.conv1.out_channels]
        with conv_autocast(net.cfg, h):
            h = run_layers(list(net.features.children())[3:], h)  # conv2 on
        return _head(net, h, batch)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Each network's output; with ``tap`` set, then the first network's features after
        conv block ``tap`` (``[B, c, h, w]``, contiguous NCHW), for stage 5's frozen trunk."""
        z, batch = self.first(x)
        layers = [list(net.features.children())[3:] for net in self.nets]  # conv2 onwards
        if len(self.nets) == 1 and not self.tap or len({len(stack) for stack in layers}) > 1:
            outs = tuple(self.tail(i, z, batch) for i in range(len(self.nets)))
            if self.tap:  # stacks of different depths: the tap costs its own pass
                outs += (self.nets[0].features_at(x.reshape(-1, *x.shape[-3:]), self.tap),)
            return outs

        def block_conv(j: int, _, h: torch.Tensor) -> torch.Tensor:
            convs = [stack[j] for stack in layers]  # one block-diagonal convolution for all
            weight = _block_diagonal([c.weight for c in convs], h)
            return F.conv2d(h, weight, torch.cat([c.bias for c in convs]))

        # ReLU and pools have no parameters: the first network's serve all. Block by block,
        # so that the first network's features can be read off after block ``tap``.
        tapped, h = None, z
        first_width = self.nets[0].features.conv1.out_channels
        with conv_autocast(self.nets[0].cfg, z):
            for block in range(2, len(layers[0]) // 3 + 2):
                if block - 1 == self.tap:
                    tapped = h[:, :first_width].contiguous()
                lo = 3 * (block - 2)
                h = run_layers(
                    layers[0][lo : lo + 3], h, lambda j, c, t, lo=lo: block_conv(lo + j, c, t)
                )
                first_width = layers[0][lo].out_channels
        if tapped is None and self.tap:
            tapped = h[:, :first_width].contiguous()
        outs, start = [], 0
        for net in self.nets:
            width = [m for m in net.features if isinstance(m, nn.Conv2d)][-1].out_channels
            outs.append(_head(net, h[:, start : start + width], batch))
            start += width
        return tuple(outs) + ((tapped,) if self.tap else ())


def _head(net: PaperCNN, h: torch.Tensor, batch: torch.Size | None) -> torch.Tensor:
    """``net``'s FC100, dropout, head (tanh for reward / safety) on its last conv features."""
    out = net.head_from_conv(h)
    return out if batch is None else out.reshape(*batch, out.shape[-1])


def _block_diagonal(weights: Sequence[torch.Tensor], like: torch.Tensor) -> torch.Tensor:
    """``[sum out, sum in, k, k]``: weight i maps input block i to output block i, zeros
    elsewhere; differentiable, in ``like``'s memory format (channels-last stays so)."""
    total = sum(w.shape[1] for w in weights)
    blocks, before = [], 0
    for w in weights:
        blocks.append(F.pad(w, (0, 0, 0, 0, before, total - before - w.shape[1])))
        before += w.shape[1]
    out = torch.cat(blocks)
    if like.dim() == 4 and like.is_contiguous(memory_format=torch.channels_last):
        out = out.contiguous(memory_format=torch.channels_last)
    return out
