"""Read recordings into one TensorDict, in RAM or streamed into memory-mapped files (pass two)."""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from . import mcap_format as fmt
from .mcap_format import RecordingError
from .scan import McapScan
from .table import PathLike, RecordingTable, read_table


class RecordingTruncatedWarning(UserWarning):
    """A recording lacked its footer (its recorder was killed); it was read up to its last chunk."""


def _truth_tensor(cols: list[list]) -> torch.Tensor:
    """Concatenate one truth key's columns: bool if all bool, int64 if all int, else float32."""
    values = [v for col in cols for v in col if v is not None]
    if all(isinstance(v, bool) for v in values):
        dtype, np_dtype = torch.bool, np.bool_
    elif all(isinstance(v, int) for v in values):
        dtype, np_dtype = torch.int64, np.int64
    else:
        dtype, np_dtype = torch.float32, np.float32
    flat = [0 if v is None else v for col in cols for v in col]
    return torch.from_numpy(np.asarray(flat, dtype=np_dtype)).to(dtype)


def _small_fields(tables: Sequence[RecordingTable]) -> TensorDict:
    n = sum(t.n for t in tables)
    label = torch.zeros(n, dtype=torch.float32)
    has_label = torch.zeros(n, dtype=torch.bool)
    is_init = torch.zeros(n, dtype=torch.bool)
    recording = torch.empty(n, dtype=torch.int64)
    start = 0
    for r, t in enumerate(tables):
        recording[start : start + t.n] = r
        is_init[start] = True  # a file always starts an episode
        for i in t.episodes:
            is_init[start + i] = True
        for i, v in t.labels.items():
            label[start + i], has_label[start + i] = float(v), True
        start += t.n
    steer = torch.tensor([s for t in tables for s in t.steer], dtype=torch.int64)
    keys = sorted({k for t in tables for k in t.truth})
    truth = {k: _truth_tensor([t.truth.get(k, [None] * t.n) for t in tables]) for k in keys}
    return TensorDict(
        {
            "action": torch.nn.functional.one_hot(steer, 3).bool(),  # none, left, right
            "pedal": torch.tensor([p for t in tables for p in t.pedal], dtype=torch.int64),
            "label": label,
            "has_label": has_label,
            "truth": TensorDict(truth, batch_size=[n]),
            "is_init": is_init,
            "episode": torch.cumsum(is_init.long(), 0) - 1,  # unique across the files
            "recording": recording,
        },
        batch_size=[n],
    )


def _fill_pixels(table: RecordingTable, pixels: np.ndarray, start: int, bar=None) -> None:
    """Copy a recording's frames into ``pixels[start:start + n]`` (CRCs were checked already)."""
    h, w = table.height, table.width
    for _, seq, _, payload in McapScan(table.path).messages({fmt.SCREEN}, validate_crcs=False):
        if seq >= table.n:
            break
        data = fmt.decode_raw_image(payload)[4]
        pixels[start + seq] = np.frombuffer(data, np.uint8).reshape(h, w, 3)
        if bar is not None:
            bar.update(1)


def read_recordings(
    paths: PathLike | Iterable[PathLike],
    memmap_dir: PathLike | None = None,
    *,
    progress: bool = False,
) -> TensorDict:
    """Read one or more recordings into a TensorDict of batch size ``[N]``, files concatenated.

    Keys: ``pixels`` uint8 [N, H, W, 3]; ``action`` bool one-hot [N, 3] (none, left, right);
    ``pedal`` int64 [N]; ``label`` float32 [N] (+1 / -1, 0 where absent); ``has_label`` bool;
    ``("truth", name)`` per truth key (bool, int64 or float32; 0 where a sample lacks it);
    ``is_init`` bool (first sample of each episode); ``episode`` int64 (unique across files);
    ``recording`` int64 (index of the file in ``paths``).

    With ``memmap_dir`` the TensorDict is memory-mapped there (``TensorDict.load_memmap`` reopens
    it) and frames are streamed into it, so recordings larger than RAM fit. A truncated file is
    read up to its last complete chunk with a :class:`RecordingTruncatedWarning`.

    Raises:
        RecordingError: a file is foreign, corrupted, lacks a channel, or sizes differ.

    Examples:
        >>> td = read_recordings(["a.mcap", "b.mcap"])  # doctest: +SKIP
        >>> td["pixels"].shape, td["action"].dtype  # doctest: +SKIP
        (torch.Size([1200, 288, 384, 3]), torch.bool)
    """
    paths = [paths] if isinstance(paths, str | Path) else list(paths)
    if not paths:
        raise ValueError("read_recordings needs at least one path")
    if memmap_dir is not None and Path(memmap_dir).exists() and any(Path(memmap_dir).iterdir()):
        raise FileExistsError(
            f"{memmap_dir} is not empty: delete it, or reopen it with load_memmap"
        )
    tables = [read_table(p) for p in paths]
    h, w = tables[0].height, tables[0].width
    for t in tables:
        if (t.height, t.width) != (h, w):
            raise RecordingError(
                t.path, f"frames are {t.height}x{t.width}, {tables[0].path.name}'s are {h}x{w}",
                "read recordings of one frame size together",
            )  # fmt: skip
        if t.truncated:
            msg = f"{t.path}: truncated (recorder killed?); read its {t.n} complete samples"
            warnings.warn(msg, RecordingTruncatedWarning, stacklevel=2)
    small = _small_fields(tables)
    n = small.batch_size[0]
    if memmap_dir is None:
        td = small.set("pixels", torch.empty(n, h, w, 3, dtype=torch.uint8))
    else:
        pixels = torch.empty(n, h, w, 3, dtype=torch.uint8, device="meta")  # no RAM
        td = small.clone(False).set("pixels", pixels).memmap_like(prefix=str(memmap_dir))
        td.update_(small)
    pix = td["pixels"].numpy()  # a view: writes go to the memmap itself
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n, desc="reading recordings", unit="frame")
    start = 0
    for t in tables:
        _fill_pixels(t, pix, start, bar)
        start += t.n
    if bar is not None:
        bar.close()
    return td
