"""block_split: whole blocks, no leak across the train / validation border, seeded."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from steer_torchrl.data import block_split


def _min_distance(a: torch.Tensor, b: torch.Tensor) -> int:
    return int(np.abs(a.numpy()[:, None] - b.numpy()[None, :]).min())


@pytest.mark.parametrize("n, block_len", [(1000, 100), (3017, 100), (777, 50)])
def test_fraction_blocks_and_gap(n, block_len):
    train, val = block_split(n, val_fraction=0.2, block_len=block_len, gap=5, seed=0)
    assert abs(len(val) / n - 0.2) <= block_len / n / 2 + 1e-9  # as close as whole blocks allow
    assert len(set(train.tolist()) & set(val.tolist())) == 0
    assert _min_distance(train, val) > 5  # FramePair's 5-frame history never reaches across
    assert len(train) >= n - len(val) - 2 * 5 * (len(val) // block_len + 1)
    # validation is made of whole blocks: every block is all-val or has no val sample
    blocks = val // block_len
    for b in blocks.unique():
        lo, hi = b * block_len, min((b + 1) * block_len, n)
        assert ((val >= lo) & (val < hi)).sum() == hi - lo
    assert train.dtype == val.dtype == torch.int64
    assert torch.all(train[1:] > train[:-1]) and torch.all(val[1:] > val[:-1])


def test_no_gap_covers_everything():
    train, val = block_split(1000, block_len=100)
    assert sorted(train.tolist() + val.tolist()) == list(range(1000))
    assert len(val) == 200


def test_seeded():
    a = block_split(5000, seed=3, gap=5)
    b = block_split(5000, seed=3, gap=5)
    c = block_split(5000, seed=4, gap=5)
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert not torch.equal(a[1], c[1])


def test_blocks_stay_inside_episodes():
    lengths = [30, 250, 5, 400, 100, 1, 214]
    episode = torch.repeat_interleave(torch.arange(len(lengths)), torch.tensor(lengths))
    n = len(episode)
    for seed in range(5):
        train, val = block_split(episode, block_len=100, gap=5, seed=seed)
        assert abs(len(val) / n - 0.2) < 0.1
        val_mask = torch.zeros(n, dtype=torch.bool)
        val_mask[val] = True
        # within an episode no train sample lies within 5 of a validation sample
        for t in train.tolist():
            lo, hi = max(0, t - 5), min(n, t + 6)
            near = val_mask[lo:hi] & (episode[lo:hi] == episode[t])
            assert not near.any()
    from tensordict import TensorDict

    td = TensorDict({"episode": episode}, batch_size=[n])
    assert all(torch.equal(x, y) for x, y in zip(block_split(td), block_split(episode)))


def test_edge_cases():
    assert [len(x) for x in block_split(0)] == [0, 0]
    assert [len(x) for x in block_split(10, val_fraction=0.0)] == [10, 0]
    with pytest.raises(ValueError):
        block_split(10, val_fraction=1.0)
