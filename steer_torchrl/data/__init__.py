"""Recording and reading driving sessions (MCAP), TensorDict datasets and leak-free splits.

``data/recording/`` is the MCAP I/O: the format (:mod:`steer_torchrl.data.recording.mcap_format`,
``docs/recording-format.md``), the crash-safe :class:`Recorder` and its writer process, and
reading back (``read_recordings``, ``summarize``). ``data/`` itself holds what is built on
the records: the datasets (``RecordingDataset``, ``FrameDataset``), splits, synthetic
recordings and video.
"""

from .dataset import RecordingDataset
from .recording.mcap_format import RecordingError
from .recording.reader import RecordingTruncatedWarning, read_recordings
from .recording.recorder import Recorder, RecordingWriteError
from .recording.summary import summarize
from .splits import block_split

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
