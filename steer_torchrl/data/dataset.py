"""RecordingDataset: recordings as a torch Dataset over a (possibly memory-mapped) TensorDict."""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from .recording.reader import read_recordings
from .recording.table import PathLike
from .splits import block_split

_SOURCES = "recordings.json"  # beside tensordict's meta.json: which files the memmap holds


class RecordingDataset(torch.utils.data.Dataset):
    """The samples of one or more recordings; ``dataset[i]`` is a TensorDict (see
    :func:`read_recordings` for its keys).

    With ``memmap_dir`` the frames are streamed into memory-mapped files there (for data
    larger than RAM); :meth:`load` reopens that directory later without reading the MCAP files.

    Args:
        paths: recording files, concatenated in this order.
        memmap_dir: an empty or missing directory to memory-map into; None keeps all in RAM.
        progress: show a progress bar while reading frames.

    Examples:
        >>> ds = RecordingDataset(["a.mcap", "b.mcap"], memmap_dir="cache/ab")  # doctest: +SKIP
        >>> train_idx, val_idx = ds.split(gap=5)  # doctest: +SKIP
        >>> RecordingDataset.load("cache/ab").td["pixels"].shape  # doctest: +SKIP
        torch.Size([1200, 288, 384, 3])
    """

    def __init__(
        self,
        paths: PathLike | Iterable[PathLike],
        memmap_dir: PathLike | None = None,
        *,
        progress: bool = False,
    ) -> None:
        paths = [paths] if isinstance(paths, str | Path) else list(paths)
        self.paths = [Path(p) for p in paths]
        self.memmap_dir = None if memmap_dir is None else Path(memmap_dir)
        self.td: TensorDictBase = read_recordings(self.paths, self.memmap_dir, progress=progress)
        if self.memmap_dir is not None:
            sources = {"recordings": [str(p) for p in self.paths]}
            (self.memmap_dir / _SOURCES).write_text(json.dumps(sources, indent=1))

    @classmethod
    def load(cls, memmap_dir: PathLike) -> RecordingDataset:
        """Reopen a dataset memory-mapped by an earlier ``RecordingDataset(..., memmap_dir)``."""
        memmap_dir = Path(memmap_dir)
        if not (memmap_dir / _SOURCES).exists():
            raise FileNotFoundError(f"{memmap_dir} holds no RecordingDataset: build it first")
        self = cls.__new__(cls)
        self.paths = [
            Path(p) for p in json.loads((memmap_dir / _SOURCES).read_text())["recordings"]
        ]
        self.memmap_dir = memmap_dir
        self.td = TensorDict.load_memmap(memmap_dir)
        return self

    def __len__(self) -> int:
        return self.td.batch_size[0]

    def __getitem__(self, index: Any) -> TensorDictBase:
        return self.td[index]

    def split(
        self, val_fraction: float = 0.2, block_len: int = 100, gap: int = 5, seed: int = 0
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Train / validation indices by whole blocks within episodes (see :func:`block_split`)."""
        return block_split(self.td, val_fraction, block_len, gap, seed)
