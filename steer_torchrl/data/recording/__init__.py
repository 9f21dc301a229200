"""MCAP I/O of driving sessions: the format, the crash-safe Recorder and its writer process, reading back.

The on-disk format is documented in :mod:`steer_torchrl.data.recording.mcap_format` and
``docs/recording-format.md``.
"""

from .mcap_format import RecordingError
from .reader import RecordingTruncatedWarning, read_recordings
from .recorder import Recorder, RecordingWriteError
from .summary import summarize

__all__ = [
    "Recorder",
    "RecordingError",
    "RecordingTruncatedWarning",
    "RecordingWriteError",
    "read_recordings",
    "summarize",
]
