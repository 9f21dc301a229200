"""A sequential MCAP scanner that reads truncated files and names what is wrong with bad ones.

``mcap``'s readers either need the summary section (absent after a crash) or raise on the
first short read, and they copy every message. This scanner walks the data section record by
record, stops cleanly at the last complete record of a truncated file, checks chunk CRCs, and
yields message payloads as zero-copy ``memoryview`` slices of the decompressed chunk.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections import Counter
from collections.abc import Iterator
from io import BytesIO
from pathlib import Path

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Metadata, Schema

from .mcap_format import RecordingError

MAGIC = b"\x89MCAP0\r\n"
_KNOWN = {int(op) for op in Opcode}
_FOOTER_TAIL = 9 + 20 + len(MAGIC)  # footer record (opcode, length, 20 bytes) + magic
_MAX_CHUNK = 1 << 32  # Recorder chunks are a few MB
_CORRUPT_FIX = "the file is damaged: restore a copy or re-record it (`mcap recover` may salvage it)"

Message = tuple[str, int, int, memoryview]  # topic, sequence, log_time, payload


class McapScan:
    """Walk one MCAP file's records in order.

    After :meth:`messages` is exhausted, ``truncated`` tells whether the file lacked its
    footer (a recorder that did not close), ``metadata`` holds the Metadata records by name,
    ``channels`` maps topic -> schema name and ``counts`` topic -> messages seen.

    Args:
        path: the MCAP file.

    Raises:
        RecordingError: not an MCAP file, or corrupted (bad CRC, bad record, bad compression).

    Examples:
        >>> scan = McapScan("run.mcap")  # doctest: +SKIP
        >>> n = sum(1 for _ in scan.messages({"/keys"}))  # doctest: +SKIP
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self.size = os.path.getsize(self.path)
            with open(self.path, "rb") as f:
                head = f.read(len(MAGIC))
                f.seek(max(0, self.size - _FOOTER_TAIL))
                tail = f.read()
        except OSError as e:
            raise RecordingError(path, f"cannot open ({e.strerror})", "check the path") from None
        if head != MAGIC:
            raise RecordingError(
                path, "not an MCAP file (no MCAP magic bytes)", "pass a recording made by Recorder"
            )
        # A closed file ends with footer + magic; without them the writer was killed.
        self.complete = (
            len(tail) == _FOOTER_TAIL and tail[0] == Opcode.FOOTER and tail[-8:] == MAGIC
        )
        self.truncated = not self.complete
        self.metadata: dict[str, dict[str, str]] = {}
        self.channels: dict[str, str] = {}
        self.counts: Counter[str] = Counter()
        self._topic: dict[int, str] = {}
        self._schema: dict[int, str] = {}

    def _corrupt(self, pos: int, what: str) -> RecordingError:
        return RecordingError(self.path, f"corrupted at byte {pos}: {what}", _CORRUPT_FIX)

    def messages(
        self, topics: set[str] | None = None, validate_crcs: bool = True
    ) -> Iterator[Message]:
        """Yield ``(topic, sequence, log_time, payload)`` for messages on ``topics`` (all if None)."""
        with open(self.path, "rb") as f:
            f.seek(len(MAGIC))
            pos = len(MAGIC)
            while True:
                head = f.read(9)
                if len(head) < 9:
                    if self.complete:
                        raise self._corrupt(pos, "the file ends inside a record")
                    return  # truncated at a record boundary: everything before it was read
                opcode, length = struct.unpack("<BQ", head)
                if opcode not in _KNOWN or (pos == len(MAGIC)) != (opcode == Opcode.HEADER):
                    raise self._corrupt(pos, f"unexpected record opcode 0x{opcode:02x}")
                if length > self.size - pos - 9:
                    if self.complete:  # a closed file cannot end early: the length is damaged
                        raise self._corrupt(pos, "a record runs past the end of the file")
                    return  # truncated inside this record: keep what came before
                body = f.read(length)
                try:
                    if opcode == Opcode.CHUNK:
                        yield from self._chunk(memoryview(body), topics, validate_crcs)
                    elif opcode == Opcode.MESSAGE:
                        yield from self._records(memoryview(head + body), topics)
                    elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                        list(self._records(memoryview(head + body), topics))
                    elif opcode == Opcode.METADATA:
                        m = Metadata.read(ReadDataStream(BytesIO(body)))
                        self.metadata[m.name] = m.metadata
                    elif opcode in (Opcode.DATA_END, Opcode.FOOTER):
                        return  # the summary section only repeats what we have seen
                except RecordingError:
                    raise
                except Exception as e:  # any parse failure inside a record means damage
                    raise self._corrupt(pos, f"bad {Opcode(opcode).name} record ({e})") from None
                pos += 9 + length

    def _chunk(self, mv: memoryview, topics: set[str] | None, validate: bool) -> Iterator[Message]:
        _, _, usize, crc, clen = struct.unpack_from("<QQQII", mv, 0)
        compression = bytes(mv[32 : 32 + clen]).decode()
        (dlen,) = struct.unpack_from("<Q", mv, 32 + clen)
        data = mv[40 + clen : 40 + clen + dlen]
        if len(data) != dlen:
            raise ValueError("chunk data shorter than declared")
        if usize > _MAX_CHUNK:  # a damaged size must not make us allocate it
            raise ValueError(f"implausible uncompressed size {usize}")
        if compression == "zstd":
            raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
        elif compression == "lz4":
            raw = lz4.frame.decompress(data)
        elif compression == "":
            raw = data
        else:
            raise ValueError(f"unknown compression {compression!r}")
        if len(raw) != usize:
            raise ValueError("decompressed size differs from the declared size")
        if validate and crc and zlib.crc32(raw) != crc:
            raise ValueError("CRC mismatch")
        yield from self._records(memoryview(raw), topics)

    def _records(self, mv: memoryview, topics: set[str] | None) -> Iterator[Message]:
        """Parse a run of records (a chunk's content, or a single top-level record)."""
        i, n = 0, len(mv)
        while i < n:
            opcode, length = struct.unpack_from("<BQ", mv, i)
            rec = mv[i + 9 : i + 9 + length]
            if len(rec) != length:
                raise ValueError("record runs past the end of its chunk")
            i += 9 + length
            if opcode == Opcode.MESSAGE:
                channel, seq, log_time = struct.unpack_from("<HIQ", rec, 0)
                topic = self._topic.get(channel)
                if topic is None:
                    raise ValueError(f"message on unknown channel {channel}")
                self.counts[topic] += 1
                if topics is None or topic in topics:
                    yield topic, seq, log_time, rec[22:]
            elif opcode == Opcode.CHANNEL:
                c = Channel.read(ReadDataStream(BytesIO(rec)))
                self._topic[c.id] = c.topic
                self.channels[c.topic] = self._schema.get(c.schema_id, "")
            elif opcode == Opcode.SCHEMA:
                s = Schema.read(ReadDataStream(BytesIO(rec)))
                self._schema[s.id] = s.name
