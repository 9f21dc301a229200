"""Train / validation splits that keep runs of consecutive frames together."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase


def _segments(n_or_episode_info: int | torch.Tensor | TensorDictBase) -> tuple[int, np.ndarray]:
    """Number of samples and the start of each episode (a block never crosses one)."""
    if isinstance(n_or_episode_info, int | np.integer):
        n = int(n_or_episode_info)
        return n, np.zeros(min(1, n), dtype=np.int64)
    ep = n_or_episode_info
    if isinstance(ep, TensorDictBase):
        ep = ep["episode"]
    ep = np.asarray(torch.as_tensor(ep).reshape(-1).cpu())
    starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1]]) if len(ep) else np.zeros(0, np.int64)
    return len(ep), starts


def block_split(
    n_or_episode_info: int | torch.Tensor | TensorDictBase,
    val_fraction: float = 0.2,
    block_len: int = 100,
    gap: int = 0,
    seed: int = 0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Split samples into train and validation indices by whole blocks of consecutive frames.

    Adjacent frames are near-duplicates, so a frame-level split would leak the validation set
    into training. Instead, each episode is cut into blocks of ``block_len`` consecutive samples
    (the last one shorter) and a seeded random choice of blocks makes the validation set,
    as close to ``val_fraction`` of all samples as whole blocks allow. ``gap`` train samples
    on each side of a validation block (within its episode) are dropped from both sets, so no
    train index lies within ``gap`` of a validation index; ``gap >= 5`` keeps FramePair's
    history (t - 0.5 s = 5 samples) from reaching across.

    Args:
        n_or_episode_info: the number of samples (one episode), an episode id per sample, or a
            TensorDict with an ``"episode"`` entry (as :func:`read_recordings` returns).
        val_fraction: target fraction of all samples in validation.
        block_len: samples per block; 100 = 10 s at 10 Hz.
        gap: train samples dropped at each border of a validation block.
        seed: seed of the block choice; the same seed gives the same split.

    Returns:
        ``(train_idx, val_idx)``, sorted int64 tensors.

    Examples:
        >>> train, val = block_split(1000, val_fraction=0.2, block_len=100, gap=5)
        >>> len(val), len(train)
        (200, 780)
    """
    if not 0.0 <= val_fraction < 1.0 or block_len < 1 or gap < 0:
        raise ValueError("need 0 <= val_fraction < 1, block_len >= 1 and gap >= 0")
    n, seg_starts = _segments(n_or_episode_info)
    seg_ends = np.r_[seg_starts[1:], n].astype(np.int64)
    blocks = [
        (b, min(b + block_len, e))
        for s, e in zip(seg_starts, seg_ends)
        for b in range(s, e, block_len)
    ]
    val = np.zeros(n, dtype=bool)
    target = val_fraction * n
    if target > 0 and blocks:
        order = np.random.default_rng(seed).permutation(len(blocks))
        total = np.cumsum([blocks[b][1] - blocks[b][0] for b in order])
        k = int(np.searchsorted(total, target))  # the first prefix of blocks reaching the target
        if k == len(total) or (k > 0 and total[k] - target > target - total[k - 1]):
            k -= 1  # one block fewer lands closer to the target
        for b in order[: k + 1]:
            val[blocks[b][0] : blocks[b][1]] = True
    train = ~val
    if gap > 0 and val.any():
        seg_of = np.repeat(np.arange(len(seg_starts)), seg_ends - seg_starts)
        near = np.zeros(n, dtype=bool)
        # i is a border: the first sample of a validation run, or the first one after it
        for i in np.flatnonzero(np.diff(np.r_[False, val, False].astype(np.int8))):
            inside = i if i < n and val[i] else i - 1  # the validation sample at this border
            seg = seg_of[inside]
            near[max(seg_starts[seg], i - gap) : min(seg_ends[seg], i + gap)] = True
        train &= ~near
    return torch.from_numpy(np.flatnonzero(train)), torch.from_numpy(np.flatnonzero(val))
