"""A 2x2 / stride-2 max-pool whose inference pass is much faster than ``nn.MaxPool2d`` on CPU.

Why (profiled with ``torch.profiler``, 1 thread; the figures: ``BENCHMARKS.md``, "What made
the decision fast"): PyTorch's CPU ``max_pool2d`` computes an argmax index per output and
vectorises over channels, of which the paper's CNN has only 6-16, so pooling conv1's 6x141x189
output was a large part of a batch-1 forward pass. Without autograd no index is needed, and the same pool as
three element-wise ``maximum`` calls on strided views takes a small fraction of that time, with
identical output.

When a gradient is needed, ``F.max_pool2d`` runs: its indexed backward is much cheaper than any
index-free one tried (compare-and-mask over the whole input), so training keeps PyTorch's exact
semantics. The acting networks (S, Q, P, R at decision time) and the DQN loss's no-grad target
passes are what gain.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["MaxPool2x2", "max_pool2x2"]


def max_pool2x2(x: torch.Tensor) -> torch.Tensor:
    """``F.max_pool2d(x, 2)`` (floor mode, no padding) of ``[..., H, W]``; see the module doc."""
    if torch.is_grad_enabled() and x.requires_grad:
        return F.max_pool2d(x, 2)
    x = x[..., : x.shape[-2] // 2 * 2, : x.shape[-1] // 2 * 2]
    rows = torch.maximum(x[..., 0::2, :], x[..., 1::2, :])
    return torch.maximum(rows[..., 0::2], rows[..., 1::2])


class MaxPool2x2(nn.MaxPool2d):
    """Drop-in for ``nn.MaxPool2d(2)`` (same repr, no parameters) using :func:`max_pool2x2`.

    Examples:
        >>> import torch
        >>> x = torch.rand(2, 6, 141, 189)
        >>> bool((MaxPool2x2()(x) == torch.nn.functional.max_pool2d(x, 2)).all())
        True
    """

    def __init__(self) -> None:
        super().__init__(kernel_size=2, stride=2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return max_pool2x2(x)
