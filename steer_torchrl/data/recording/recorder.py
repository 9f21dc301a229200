"""Recorder: write a driving session to MCAP as it happens, safely against being killed."""

from __future__ import annotations

import atexit
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from . import mcap_format as fmt
from .mcap_writer import ChunkWriter
from .writer_process import WriterProcess, WriterProcessError

BACKGROUNDS = ("inline", "process")


class RecordingWriteError(RuntimeError):
    """Writing a recording failed (a full disk, the writer process gone, ...).

    The file keeps every chunk written before the failure and reads back as a recording cut
    short (see :func:`steer_torchrl.data.read_recordings`).
    """


def default_background() -> str:
    """What ``background=None`` picks: ``"process"`` where a process may use 2 or more CPUs
    (POSIX), else ``"inline"``; measured in ``BENCHMARKS.md``, "Recording overhead"."""
    usable = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    cpus = len(usable) if usable else os.cpu_count() or 1
    return "process" if os.name == "posix" and cpus >= 2 else "inline"


def _scalar(name: str, v: Any) -> bool | int | float:
    if type(v) in (bool, int, float):  # the common case, checked first: add() is hot
        return v
    if hasattr(v, "item"):  # numpy / torch scalars
        v = v.item()
    if isinstance(v, bool | int | float):
        return v
    raise TypeError(f"truth[{name!r}] must be a scalar number or bool, got {type(v).__name__}")


class Recorder:
    """Write samples (screen, keys, label, truth) to an MCAP recording at a nominal 10 Hz.

    Episodes: call :meth:`begin_episode` before an episode's first sample; a sample added
    before any call opens episode 0. Sample ``i`` gets ``log_time = start + i / sample_rate_hz``.

    Crash safety: samples are flushed to the OS in chunks of ``chunk_samples`` (0.5 s by
    default); in the background at most ``chunk_samples`` more wait for the writer. A process
    killed with SIGKILL therefore loses at most ``2 * chunk_samples`` samples (10 = one
    second); the reader reads such a file up to its last complete chunk. The writer process
    dies with the recording process (on Linux; elsewhere it first writes what it was handed).

    Where the writing happens (``background``):

    - ``"process"`` (the default where 2 or more CPUs may be used): a writer process
      (:mod:`.writer_process`) compresses and writes; ``add`` copies the frame into a
      shared-memory slot and sends a small message: the least time in the session loop.
    - ``"inline"`` (``False``): ``add`` compresses and writes itself, in the session loop
      (and slower there than alone: caches are cold after the game's step), no copy.

    (A writer thread was a third way; on a busy 2-core machine it was slower than inline, GIL
    hand-offs under preemption, and it is gone.)

    Measured in ``BENCHMARKS.md``, "Recording overhead".

    Args:
        path: the ``.mcap`` file to create (overwritten).
        kind: ``"demos"``, ``"reward-labels"`` or ``"safety"``: what the labels mean.
        track: track name (default for episodes that do not name one).
        instructor: who gave the keys / labels.
        sample_rate_hz: nominal sample rate, 10 Hz in the paper.
        metadata: free-form JSON-serializable dict kept with the recording.
        chunk_samples: samples per MCAP chunk (smaller: less lost on a crash, more overhead).
        compression: chunk compression, ``"zstd"`` (default), ``"lz4"`` or ``"none"``.
        background: where to compress and write: ``"process"`` (or True), ``"inline"`` (or
            False); None (default): :func:`default_background`.

    Examples:
        >>> import numpy as np, tempfile
        >>> from steer_torchrl.data import Recorder, read_recordings
        >>> path = tempfile.mkdtemp() + "/demo.mcap"
        >>> with Recorder(path, kind="demos", track="oval") as rec:
        ...     _ = rec.begin_episode()
        ...     for i in range(3):
        ...         _ = rec.add(np.zeros((288, 384, 3), np.uint8), steer=1, pedal=1,
        ...                     truth={"speed": 50.0, "on_road": True})
        >>> read_recordings(path)["action"].shape
        torch.Size([3, 3])
    """

    def __init__(
        self,
        path: str | Path,
        *,
        kind: str = "demos",
        track: str = "",
        instructor: str = "",
        sample_rate_hz: float = 10.0,
        metadata: dict[str, Any] | None = None,
        chunk_samples: int = 5,
        compression: str = "zstd",
        background: bool | str | None = None,
    ) -> None:
        if kind not in fmt.KINDS:
            raise ValueError(f"kind must be one of {fmt.KINDS}, got {kind!r}")
        if compression not in ("zstd", "lz4", "none"):
            raise ValueError(f"compression must be zstd, lz4 or none, got {compression!r}")
        if chunk_samples < 1 or sample_rate_hz <= 0:
            raise ValueError("chunk_samples must be >= 1 and sample_rate_hz > 0")
        if background is None:
            background = default_background()
        elif type(background) is bool:
            background = "process" if background else "inline"
        if background not in BACKGROUNDS:
            raise ValueError(f"background must be one of {BACKGROUNDS}, got {background!r}")
        self.background = background
        self.path = Path(path)
        self.kind, self.track = kind, track
        self.start_time_ns = time.time_ns()
        self.period_ns = round(1e9 / sample_rate_hz)
        self._meta = {
            "format": fmt.FORMAT_NAME,
            "format_version": fmt.FORMAT_VERSION,
            "kind": kind,
            "track": track,
            "instructor": instructor,
            "sample_rate_hz": repr(float(sample_rate_hz)),
            "start_time_ns": str(self.start_time_ns),
            "extra": json.dumps(metadata or {}),
        }
        self._chunk_samples = chunk_samples
        self._samples = 0
        self._episodes = 0  # episodes begun so far (the last may have no sample yet)
        self._episodes_written = 0
        self._episode_open = False  # whether begin_episode awaits its first sample
        self._episode_info: dict[str, Any] = {}
        self._prefix: bytes | None = None
        self._shape: tuple[int, ...] | None = None
        self._counts = {"label_pos": 0, "label_neg": 0}
        self._tracks: set[str] = set()
        self._error: BaseException | None = None
        self._closed = False
        self._pid = os.getpid()
        self._file = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        try:
            self._writer = ChunkWriter(self._file, compression=compression)
            self._writer.start(profile=fmt.PROFILE, library=f"steer-torchrl/{fmt.FORMAT_VERSION}")
            self._ids = fmt.register_channels(self._writer)
            self._writer.flush()  # even a file killed before its first chunk names its channels
            self._process: WriterProcess | None = None
            if background == "process":  # it goes on writing the file; we write no more
                ids = {topic.strip("/"): cid for topic, cid in self._ids.items()}
                self._process = WriterProcess(self._file, self._writer, ids, chunk_samples)
                self._file.close()
        except (WriterProcessError, OSError) as e:
            self._file.close()
            raise RecordingWriteError(f"{self.path}: cannot record: {e}") from e
        except BaseException:
            self._file.close()
            raise
        atexit.register(self.close)  # a forgotten close still leaves a complete file

    @property
    def samples(self) -> int:
        """Samples added so far."""
        return self._samples

    def begin_episode(self, track: str | None = None, **info: Any) -> int:
        """Start a new episode at the next sample; returns its index. ``info`` is JSON-kept.

        Calling it again before any sample of the new episode only replaces its track / info.
        """
        json.dumps(info)  # fail here, not later in the writer thread
        if not self._episode_open:
            self._episodes += 1
            self._episode_open = True
        self._episode_info = {"track": self.track if track is None else track, "info": info}
        return self._episodes - 1

    def add(
        self,
        frame: Any,
        *,
        steer: int,
        pedal: int = 0,
        label: int | None = None,
        truth: dict[str, Any] | None = None,
    ) -> int:
        """Record one sample; returns its index.

        Args:
            frame: RGB uint8 screen, H x W x 3 (numpy or torch); the size is fixed per file.
            steer: 0 none, 1 left, 2 right.
            pedal: 0 none, 1 throttle, 2 brake.
            label: instructor label +1 / -1; None or 0 for none (demonstrations carry none).
            truth: scalar simulator truth (numbers / bools), for metrics only.
        """
        if self._closed:
            raise RuntimeError(f"{self.path}: Recorder is closed")
        if self._error is not None:
            raise RecordingWriteError(f"{self.path}: writing failed: {self._error!r}")
        frame = np.asarray(frame.numpy() if hasattr(frame, "numpy") else frame)
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise ValueError(f"frame must be uint8 H x W x 3, got {frame.dtype} {frame.shape}")
        if self._shape is not None and frame.shape != self._shape:
            raise ValueError(
                f"frame size {frame.shape} differs from this recording's {self._shape}"
            )
        if int(steer) not in (0, 1, 2) or int(pedal) not in (0, 1, 2):
            raise ValueError(f"steer and pedal must be 0, 1 or 2, got {steer}, {pedal}")
        if label is not None and int(label) == 0:
            label = None  # the reader's convention: 0 means "no label"
        if label is not None and int(label) not in (-1, 1):
            raise ValueError(f"label must be +1, -1 or None, got {label}")
        if label is not None and self.kind == "demos":
            raise ValueError(
                "a 'demos' recording carries no labels; use 'reward-labels' or 'safety'"
            )
        truth = {k: _scalar(k, v) for k, v in (truth or {}).items()}
        # the sample is valid: only now change the recorder's state
        if self._shape is None:
            prefix = fmt.raw_image_prefix(frame.shape[0], frame.shape[1])
            meta = self._meta | {
                "frame_height": str(frame.shape[0]),
                "frame_width": str(frame.shape[1]),
            }
            if self._process is not None:  # the child writes this metadata before sample 0
                self._call(
                    self._process.set_frame, frame.shape, prefix, fmt.RECORDING_METADATA, meta
                )
            self._shape, self._prefix, self._meta = frame.shape, prefix, meta
        if label is not None:
            self._counts["label_pos" if int(label) > 0 else "label_neg"] += 1
        if self._samples == 0 and not self._episode_open:
            self.begin_episode()
        episode = None
        if self._episode_open:
            episode = {"episode": self._episodes - 1, **self._episode_info}
            self._tracks.add(self._episode_info["track"])
            self._episode_open = False
            self._episodes_written += 1
        i = self._samples
        t = self.start_time_ns + i * self.period_ns
        if self._process is not None:
            label = None if label is None else int(label)
            item = (i, t, time.time_ns(), int(steer), int(pedal), label, truth, episode)
            self._call(self._process.put, frame, item)
            self._samples += 1
            return i
        image = fmt.raw_image_parts(frame, t, self._prefix)  # the compressor reads it, no copy
        item = (i, t, time.time_ns(), image, int(steer), int(pedal), label, truth, episode)
        try:
            self._write(item)
        except OSError as e:  # a half-written sample: refuse further samples
            self._error = e
            raise RecordingWriteError(f"{self.path}: writing failed: {e}") from e
        except BaseException as e:
            self._error = e
            raise
        self._samples += 1
        return i

    def _call(self, method, *args) -> None:
        try:
            method(*args)
        except (WriterProcessError, OSError) as e:
            self._error = e
            raise RecordingWriteError(f"{self.path}: writing failed: {e}") from e

    def _write(self, item: tuple) -> None:
        i, t, pub, image, steer, pedal, label, truth, episode = item
        w, ids = self._writer, self._ids
        if i == 0:  # metadata goes before the first chunk, so a truncated file has it
            w.add_metadata(fmt.RECORDING_METADATA, self._meta)
        if episode is not None:
            w.add_message(ids[fmt.EPISODE], t, json.dumps(episode).encode(), pub, i)
        w.add_message(ids[fmt.SCREEN], t, image, pub, i)
        w.add_message(ids[fmt.KEYS], t, b'{"steer":%d,"pedal":%d}' % (steer, pedal), pub, i)
        w.add_message(ids[fmt.TRUTH], t, json.dumps(truth).encode(), pub, i)
        if label is not None:
            w.add_message(ids[fmt.LABEL], t, b'{"label":%d}' % int(label), pub, i)
        if (i + 1) % self._chunk_samples == 0:
            w.flush()  # finish the chunk and hand it to the OS: it survives SIGKILL

    def close(self) -> None:
        """Write the remaining samples, the summary and the MCAP footer; idempotent."""
        if self._closed or os.getpid() != self._pid:  # a fork's copy (its atexit) owns nothing
            return
        self._closed = True
        atexit.unregister(self.close)
        if self._process is not None:
            self._close_process()
            return
        try:
            if self._error is None:
                self._writer.flush()
                if self._samples == 0:
                    self._writer.add_metadata(fmt.RECORDING_METADATA, self._meta)
                self._writer.add_metadata(fmt.SUMMARY_METADATA, self._summary())
                self._writer.finish()
        finally:
            self._file.close()
        if self._error is not None:
            raise RecordingWriteError(f"{self.path}: writing failed: {self._error!r}")

    def _summary(self) -> dict[str, str]:
        return {
            "samples": str(self._samples),
            "episodes": str(self._episodes_written),
            "label_pos": str(self._counts["label_pos"]),
            "label_neg": str(self._counts["label_neg"]),
            "tracks": json.dumps(sorted(self._tracks)),
        }

    def _close_process(self) -> None:
        metadata = [(fmt.RECORDING_METADATA, self._meta)] if self._samples == 0 else []
        metadata.append((fmt.SUMMARY_METADATA, self._summary()))
        if self._error is not None:
            self._process.kill()
            raise RecordingWriteError(f"{self.path}: writing failed: {self._error}")
        try:
            self._process.close(metadata)
        except (WriterProcessError, OSError) as e:
            self._error = e
            raise RecordingWriteError(f"{self.path}: writing failed: {e}") from e

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
