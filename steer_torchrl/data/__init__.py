"""Recording and reading driving sessions (MCAP), TensorDict datasets and leak-free splits.

The on-disk format is documented in :mod:`steer_torchrl.data.mcap_format` and
``docs/recording-format.md``.
"""

from .dataset import RecordingDataset
from .mcap_format import RecordingError
from .reader import RecordingTruncatedWarning, read_recordings
from .recorder import Recorder, RecordingWriteError
from .splits import block_split
from .summary import summarize

__all__ = [
    "Recorder",
    "RecordingDataset",
    "RecordingError",
    "RecordingTruncatedWarning",
    "RecordingWriteError",
    "block_split",
    "read_recordings",
    "summarize",
]
