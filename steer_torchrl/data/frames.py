"""FrameDataset: recordings as the network sees them, built with the live env's transforms.

Each recorded screen goes once through the live env's own :class:`Preprocess` and
:class:`SpeedIndicatorMask` and is kept as the env's uint8 ``frame``, 3x144x192: 83 KB a frame
instead of the 663 KB of a float pair. :class:`FramePair`'s rule (``pair_indices``) gives each
sample the index of its frame 0.5 s earlier within its episode; a batch is assembled on demand,
uint8 like the live ``observation``, then the recipe's own observation transforms
(:func:`~steer_torchrl.envs.observation_transforms`, ``env.extra_transforms``) run on it, as
they do in the live env. So a recorded sample and the live one give identical tensors.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from steer_torchrl.data.frames import FrameDataset
    >>> td = TensorDict(pixels=torch.zeros(8, 288, 384, 3, dtype=torch.uint8),
    ...                 is_init=torch.tensor([1, 0, 0, 0, 0, 0, 0, 0], dtype=torch.bool),
    ...                 action=torch.eye(3, dtype=torch.bool)[torch.zeros(8, dtype=torch.long)],
    ...                 batch_size=[8])
    >>> ds = FrameDataset(td)
    >>> obs = ds.batch(torch.tensor([0, 7]))["observation"]
    >>> obs.shape, obs.dtype
    (torch.Size([2, 6, 144, 192]), torch.uint8)
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from steer_torchrl.envs.make_env import EnvConfig, observation_transforms
from steer_torchrl.transforms import Preprocess, SpeedIndicatorMask, pair_indices

__all__ = ["FrameDataset"]

_KEEP = ("action", "label", "has_label", "is_init", "episode", "recording", "truth")


class FrameDataset:
    """Network-ready samples of one or more recordings (see the module docstring).

    Args:
        td: a TensorDict from :func:`steer_torchrl.data.read_recordings` (``pixels``,
            ``is_init``, ``action`` and whatever labels / truth it has).
        env: the env settings whose transforms the live agent uses (screen size, input size,
            frame gap, ``extra_transforms``). Defaults to :class:`EnvConfig`'s.
        chunk: frames preprocessed at a time.
        memmap_dir: keep the frames memory-mapped there (for data larger than RAM).
        progress: show a progress bar.
    """

    def __init__(
        self,
        td: TensorDictBase,
        env: EnvConfig | None = None,
        chunk: int = 512,
        memmap_dir: str | Path | None = None,
        progress: bool = False,
    ) -> None:
        env = env or EnvConfig()
        n = td.batch_size[0]
        h, w = td["pixels"].shape[1:3]
        if (h, w) != (env.game.height, env.game.width):
            raise ValueError(
                f"recorded frames are {h}x{w} but the env's screen is "
                f"{env.game.height}x{env.game.width}; set env.game.height/width to match"
            )
        self.env = env
        self.transform = observation_transforms(env, offline=True)
        pre = Preprocess(height=env.input_height, width=env.input_width)
        mask = SpeedIndicatorMask(screen_size=(h, w))
        frames = torch.empty(n, 3, env.input_height, env.input_width, dtype=torch.uint8)
        if memmap_dir is not None:
            frames = TensorDict(frames=frames, batch_size=[n]).memmap_like(str(memmap_dir))[
                "frames"
            ]
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=n, desc="preprocessing frames", unit="frame")
        for start in range(0, n, chunk):
            part = TensorDict(pixels=td["pixels"][start : start + chunk], batch_size=[])
            frame = mask(pre(part))["frame"]
            frames[start : start + chunk] = frame
            if bar is not None:
                bar.update(frame.shape[0])
        if bar is not None:
            bar.close()
        self.frames = frames
        self.prev = pair_indices(td["is_init"].reshape(-1).bool(), env.frame_gap)
        self.meta = td.select(*[k for k in _KEEP if k in td.keys()]).clone()

    @classmethod
    def from_recordings(
        cls,
        paths: str | Path | Iterable[str | Path],
        env: EnvConfig | None = None,
        progress: bool = False,
        scratch_dir: str | Path | None = None,
    ) -> FrameDataset:
        """Read recordings (:func:`read_recordings`) and preprocess them.

        Args:
            paths: the recordings.
            env: the live env's settings (see the class).
            progress: show progress bars.
            scratch_dir: memory-map the native-size frames there while preprocessing (a
                70 000-sample session is 23 GB at 384x288), and delete them after.
        """
        import shutil
        import tempfile

        from steer_torchrl.data.recording.reader import read_recordings

        if scratch_dir is None:
            return cls(read_recordings(paths, progress=progress), env, progress=progress)
        Path(scratch_dir).mkdir(parents=True, exist_ok=True)
        tmp = tempfile.mkdtemp(dir=scratch_dir, prefix="raw-")
        try:
            td = read_recordings(paths, memmap_dir=tmp, progress=progress)
            return cls(td, env, progress=progress)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    @classmethod
    def concat(cls, datasets: Iterable[FrameDataset]) -> FrameDataset:
        """Several datasets as one (e.g. demonstrations plus DAgger's corrections, each read
        once). Episodes stay apart and get fresh numbers; ``recording`` numbers the source
        recordings across all of them (a dataset without it counts as one); truth keys one
        lacks read 0.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> td = TensorDict(pixels=torch.zeros(4, 288, 384, 3, dtype=torch.uint8),
            ...                 is_init=torch.tensor([1, 0, 0, 0], dtype=torch.bool),
            ...                 episode=torch.zeros(4, dtype=torch.long), batch_size=[4])
            >>> both = FrameDataset.concat([FrameDataset(td), FrameDataset(td)])
            >>> len(both), both.meta["episode"].tolist(), both.meta["recording"].tolist()
            (8, [0, 0, 0, 0, 1, 1, 1, 1], [0, 0, 0, 0, 1, 1, 1, 1])
        """
        datasets = list(datasets)
        if not datasets:
            raise ValueError("FrameDataset.concat needs at least one dataset")
        out = cls.__new__(cls)
        out.env = datasets[0].env
        out.transform = datasets[0].transform
        out.frames = torch.cat([d.frames for d in datasets])
        offsets = [0]
        for d in datasets:
            offsets.append(offsets[-1] + len(d))
        out.prev = torch.cat([d.prev + o for d, o in zip(datasets, offsets)])
        metas = [d.meta.clone() for d in datasets]
        truth_keys = sorted({k for m in metas if "truth" in m.keys() for k in m["truth"].keys()})
        dtypes = {}
        for m in metas:
            for k in truth_keys:
                if "truth" in m.keys() and k in m["truth"].keys():
                    dtypes.setdefault(k, m["truth", k].dtype)
        base = recs = 0
        for m in metas:
            if "episode" in m.keys():
                m["episode"] = m["episode"] - m["episode"].min() + base
                base = int(m["episode"].max()) + 1
            if "recording" not in m.keys():
                m["recording"] = torch.zeros(m.batch_size, dtype=torch.long)
            m["recording"] = m["recording"] - m["recording"].min() + recs
            recs = int(m["recording"].max()) + 1
            if truth_keys:
                if "truth" not in m.keys():
                    m["truth"] = TensorDict({}, batch_size=m.batch_size)
                for k in truth_keys:
                    if k not in m["truth"].keys():
                        m["truth", k] = torch.zeros(m.batch_size, dtype=dtypes[k])
        out.meta = torch.cat(metas)
        return out

    def __len__(self) -> int:
        return self.frames.shape[0]

    def observation(self, idx: torch.Tensor) -> torch.Tensor:
        """The network input ``[B, 6, h, w]`` of samples ``idx``: frames t and t - gap, after
        the recipe's observation transforms (uint8 when it adds none)."""
        return self.batch(idx).get("observation")

    def batch(self, idx: torch.Tensor) -> TensorDict:
        """Samples ``idx`` as a TensorDict: ``observation`` plus the recorded keys and labels."""
        idx = torch.as_tensor(idx, dtype=torch.long)
        out = self.meta[idx]
        out.set("observation", torch.cat([self.frames[idx], self.frames[self.prev[idx]]], 1))
        return self.transform(out) if len(self.transform) else out
