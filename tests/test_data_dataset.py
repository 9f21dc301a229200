"""Memory-mapped datasets: frames streamed to disk, reopened without the MCAP files."""

from __future__ import annotations

import pytest
import torch
from tensordict import MemoryMappedTensor, TensorDict

from steer_torchrl.data import RecordingDataset, read_recordings
from steer_torchrl.data.synthetic import write_synthetic


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    return [write_synthetic(d / "a.mcap", 33), write_synthetic(d / "b.mcap", 21, kind="safety")]


def test_memmap_matches_in_ram(recordings, tmp_path):
    in_ram = read_recordings(recordings)
    mm = read_recordings(recordings, tmp_path / "mm")
    assert isinstance(mm["pixels"], MemoryMappedTensor)
    assert isinstance(mm["truth", "speed"], MemoryMappedTensor)
    assert (tmp_path / "mm" / "pixels.memmap").stat().st_size == in_ram["pixels"].numel()
    assert (mm == in_ram).all()
    reopened = TensorDict.load_memmap(tmp_path / "mm")
    assert (reopened == in_ram).all()


def test_memmap_dir_must_be_empty(recordings, tmp_path):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(FileExistsError):
        read_recordings(recordings, tmp_path / "full")


def test_dataset_build_load_split(recordings, tmp_path):
    ds = RecordingDataset(recordings, memmap_dir=tmp_path / "ds")
    assert len(ds) == 54
    item = ds[3]
    assert item["pixels"].shape == (48, 64, 3) and item["action"].shape == (3,)
    again = RecordingDataset.load(tmp_path / "ds")
    assert again.paths == ds.paths and (again.td == ds.td).all()
    train, val = again.split(val_fraction=0.2, block_len=10, gap=5)
    assert len(val) > 0 and len(train) > 0
    assert len(set(train.tolist()) & set(val.tolist())) == 0
    batch = torch.utils.data.DataLoader(ds, batch_size=8, collate_fn=lambda x: torch.stack(x))
    assert next(iter(batch))["pixels"].shape == (8, 48, 64, 3)
    with pytest.raises(FileNotFoundError):
        RecordingDataset.load(tmp_path / "nothing")
    assert RecordingDataset(recordings[0]).td.batch_size == torch.Size([33])
