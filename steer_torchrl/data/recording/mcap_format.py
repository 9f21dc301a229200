"""The on-disk recording format: one MCAP file per recording session.

A recording is the 10 Hz stream a player produces while driving: the screen, the keys, an
optional instructor label, the simulator's truth (metrics only) and episode boundaries. Each
sample ``i`` is written as one message per per-sample channel, all with

- ``sequence = i`` (the sample index in the file; the reader keys samples on it),
- ``log_time = start_time_ns + i * period_ns`` (a nominal clock: ``period_ns = 1e9 / rate``,
  100 ms at 10 Hz; ``start_time_ns`` is the wall clock when the Recorder was opened, so Foxglove
  shows real dates and consecutive samples sit exactly one period apart),
- ``publish_time`` = the wall clock (ns) at which the Recorder received the sample (jitter shows
  there, never in ``log_time``).

Channels (``docs/recording-format.md`` describes each field):

======== ======================================= ======== ====================================
topic    schema (schema encoding)                messages written
======== ======================================= ======== ====================================
/screen  foxglove.RawImage (protobuf)            protobuf every sample, ``rgb8``, raw rows
/keys    steer_torchrl.Keys (jsonschema)         json     every sample: ``{"steer", "pedal"}``
/truth   steer_torchrl.Truth (jsonschema)        json     every sample: scalar dict
/label   steer_torchrl.Label (jsonschema)        json     labelled samples: ``{"label": +-1}``
/episode steer_torchrl.EpisodeBegin (jsonschema) json     each episode's first sample
======== ======================================= ======== ====================================

Frames are stored raw (lossless, byte-identical) in chunks of 5 samples compressed with zstd
level 1 (with zstd's checksum). Chosen by measurement (``tools/bench_record_io.py``, synthetic
288x384 road renders; the figures: ``BENCHMARKS.md``, "Encoding") among
``mcap``'s Writer with a protobuf RawImage (uncompressed, lz4, zstd level 3), a PNG
CompressedImage or a base64 JSON RawImage, and our ``ChunkWriter`` with a hand-encoded
RawImage (uncompressed, lz4, zstd level 3 or 1): zstd level 1 through ``ChunkWriter`` costs the
least CPU per frame, for files close to the smallest. PNG is much slower than raw + zstd and
bigger; base64 JSON is much slower too. ``mcap``'s Writer copies frames through ``BytesIO`` and
CRCs whole chunks under the GIL, hence our ``ChunkWriter`` (same records, read by ``mcap``'s
readers).

Recording-level metadata is an MCAP Metadata record named ``steer_torchrl.recording`` (written
before the first chunk) and, on a clean close, ``steer_torchrl.summary`` (counts, so that
``summarize`` reads no chunk). All values are strings, as MCAP requires.
"""

from __future__ import annotations

import json
import struct
from typing import Any

import numpy as np

from ...errors import UserError
from .mcap_writer import raw_image_head, varint

FORMAT_NAME = "steer-torchrl-recording"
FORMAT_VERSION = "1"
PROFILE = ""  # no MCAP profile: our channels mix protobuf and json, which no profile covers
RECORDING_METADATA = "steer_torchrl.recording"
SUMMARY_METADATA = "steer_torchrl.summary"
KINDS = ("demos", "reward-labels", "safety")

SCREEN, KEYS, TRUTH, LABEL, EPISODE = "/screen", "/keys", "/truth", "/label", "/episode"
TOPICS = (SCREEN, KEYS, TRUTH, LABEL, EPISODE)
PER_SAMPLE_TOPICS = (SCREEN, KEYS, TRUTH)  # a sample is complete when all three hold it

RAW_IMAGE = "foxglove.RawImage"
JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    KEYS: {
        "title": "steer_torchrl.Keys",
        "type": "object",
        "properties": {
            "steer": {
                "type": "integer",
                "enum": [0, 1, 2],
                "description": "0 none, 1 left, 2 right",
            },
            "pedal": {
                "type": "integer",
                "enum": [0, 1, 2],
                "description": "0 none, 1 throttle, 2 brake",
            },
        },
        "required": ["steer", "pedal"],
    },
    TRUTH: {
        "title": "steer_torchrl.Truth",
        "description": "Simulator truth for metrics and instructors only; any scalar keys.",
        "type": "object",
        "properties": {
            "lane_index": {"type": "integer"},
            "on_road": {"type": "boolean"},
            "heading_error": {"type": "number", "description": "rad"},
            "lateral_offset": {"type": "number", "description": "m"},
            "speed": {"type": "number", "description": "km/h"},
            "off_road_event": {"type": "boolean"},
            "crash_event": {"type": "boolean"},
            "wrong_way": {"type": "boolean"},
        },
        "additionalProperties": {"type": ["number", "boolean"]},
    },
    LABEL: {
        "title": "steer_torchrl.Label",
        "description": "Instructor label of this sample: reward or safety label, per the kind.",
        "type": "object",
        "properties": {"label": {"type": "integer", "enum": [-1, 1]}},
        "required": ["label"],
    },
    EPISODE: {
        "title": "steer_torchrl.EpisodeBegin",
        "description": "Marks the first sample of an episode (the message's sequence).",
        "type": "object",
        "properties": {
            "episode": {"type": "integer", "description": "episode index in this file, from 0"},
            "track": {"type": "string"},
            "info": {"type": "object"},
        },
        "required": ["episode"],
    },
}


class RecordingError(UserError, ValueError):
    """A file that cannot be read as a recording; the message is one line: file, problem, fix."""

    def __init__(self, path: Any, problem: str, fix: str) -> None:
        super().__init__(f"{path}: {problem}; {fix}")


def raw_image_descriptor_set() -> bytes:
    """The serialized ``FileDescriptorSet`` of ``foxglove.RawImage`` (MCAP protobuf schema data)."""
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from google.protobuf.descriptor_pb2 import FileDescriptorSet

    fds, seen = FileDescriptorSet(), set()

    def add(fd: Any) -> None:  # dependencies first, as protobuf decoders expect
        for dep in fd.dependencies:
            if dep.name not in seen:
                seen.add(dep.name)
                add(dep)
        fd.CopyToProto(fds.file.add())

    add(RawImage.DESCRIPTOR.file)
    return fds.SerializeToString()


def register_channels(writer: Any, topics: tuple[str, ...] = TOPICS) -> dict[str, int]:
    """Register our schemas and channels on an ``mcap.writer.Writer``; returns topic -> id."""
    ids = {}
    for topic in topics:
        if topic == SCREEN:
            sid = writer.register_schema(RAW_IMAGE, "protobuf", raw_image_descriptor_set())
            ids[topic] = writer.register_channel(topic, "protobuf", sid)
        else:
            schema = JSON_SCHEMAS[topic]
            data = json.dumps(schema).encode()
            sid = writer.register_schema(schema["title"], "jsonschema", data)
            ids[topic] = writer.register_channel(topic, "json", sid)
    return ids


# --- foxglove.RawImage, hand-encoded ---------------------------------------------------------
# protobuf's own serializer copies the frame twice (into the message, then out); writing the
# wire format ourselves costs one copy. Fields: timestamp=1 (message), width=2, height=3,
# step=5 (fixed32), encoding=4, frame_id=7 (string), data=6 (bytes); any order is valid protobuf.


def raw_image_prefix(height: int, width: int, frame_id: str = "screen") -> bytes:
    """The constant part of a frame's RawImage message (size, encoding, frame id)."""
    fid = frame_id.encode()
    return b"".join(
        (
            b"\x15" + struct.pack("<I", width),
            b"\x1d" + struct.pack("<I", height),
            b"\x22\x04rgb8",
            b"\x2d" + struct.pack("<I", width * 3),
            b"\x3a" + varint(len(fid)) + fid,
        )
    )


def raw_image_parts(frame: np.ndarray, time_ns: int, prefix: bytes) -> tuple[bytes, memoryview]:
    """A frame's RawImage message as ``(fields, pixels)``: joined, they are the message; the
    pixels are a view of ``frame``, not a copy."""
    pixels = memoryview(np.ascontiguousarray(frame)).cast("B")
    return raw_image_head(time_ns, frame.nbytes, prefix), pixels


def encode_raw_image(frame: np.ndarray, time_ns: int, prefix: bytes) -> bytes:
    """Serialize an RGB uint8 H x W x 3 frame as ``foxglove.RawImage`` (one copy of the pixels).

    Examples:
        >>> frame = np.zeros((2, 3, 3), np.uint8)
        >>> msg = encode_raw_image(frame, 10**9, raw_image_prefix(2, 3))
        >>> decode_raw_image(memoryview(msg))[:4]
        (2, 3, 'rgb8', 9)
    """
    return b"".join(raw_image_parts(frame, time_ns, prefix))


def decode_raw_image(buf: memoryview) -> tuple[int, int, str, int, memoryview]:
    """Parse a RawImage message: ``(height, width, encoding, step, data)``, data not copied.

    Raises:
        ValueError: the bytes are not a valid RawImage.
    """
    height = width = step = 0
    encoding, data = "", memoryview(b"")
    i, n = 0, len(buf)
    while i < n:
        tag, i = _read_varint(buf, i)
        field, wire = tag >> 3, tag & 7
        if wire == 0:
            _, i = _read_varint(buf, i)
        elif wire == 5:
            value = int.from_bytes(buf[i : i + 4], "little")
            i += 4
            if field == 2:
                width = value
            elif field == 3:
                height = value
            elif field == 5:
                step = value
        elif wire == 2:
            length, i = _read_varint(buf, i)
            if i + length > n:
                raise ValueError("field runs past the end of the message")
            if field == 6:
                data = buf[i : i + length]
            elif field == 4:
                encoding = bytes(buf[i : i + length]).decode()
            i += length
        elif wire == 1:
            i += 8
        else:
            raise ValueError(f"bad protobuf wire type {wire}")
    if i != n:
        raise ValueError("message ends inside a field")
    return height, width, encoding, step, data


def _read_varint(buf: memoryview, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if i >= len(buf) or shift > 63:
            raise ValueError("truncated or overlong varint")
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, i
        shift += 7
