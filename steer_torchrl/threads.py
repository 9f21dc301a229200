"""Torch's intra-op thread count, set for a block of work.

A driving loop runs the game and batch-1 inference in one process: many small ops, which
extra threads slow down (on a busy 2-core machine a small 2-thread op can take far longer
than on one thread: BENCHMARKS.md, "One supervised training step"). Training on batches is
the opposite. So each loop picks its own count.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch

__all__ = ["torch_threads"]


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Use ``n`` intra-op threads inside the block (0 leaves torch's setting), then restore it.

    Examples:
        >>> import torch
        >>> before = torch.get_num_threads()
        >>> with torch_threads(1):
        ...     torch.get_num_threads()
        1
        >>> torch.get_num_threads() == before
        True
    """
    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
