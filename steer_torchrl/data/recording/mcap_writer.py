"""ChunkWriter: a lean chunked MCAP writer built on ``mcap``'s record classes.

Why not ``mcap.writer.Writer``: for a 288x384 frame it spends its CPU time (measured by
``tools/bench_record_io.py``) copying the frame through ``BytesIO`` three times, CRC-ing the
uncompressed chunk and zstd-compressing it at level 3, mostly while holding the GIL, so a
writer thread does not help. This writer streams each message straight into the chunk's
compressor (no copy of the frame, the compression releases the GIL) and protects chunks with
the codec's own checksum (zstd's XXH64 frame checksum, lz4's content checksum); the MCAP
chunk CRC, optional in the spec, is written only for uncompressed chunks. It writes the same records, message indexes and
summary section as ``mcap``'s Writer, so ``mcap``'s readers, the ``mcap`` CLI and Foxglove
read the files as usual.

Schemas, channels and metadata are written as top-level records as soon as they are
registered, so even a file truncated before its first chunk names its channels.
"""

from __future__ import annotations

import struct
import zlib
from collections import defaultdict
from collections.abc import Sequence
from typing import IO

import lz4.frame
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"
_SMALL = 4096  # bytes: parts below this are batched before compression
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel, sequence, log, publish time


class ChunkWriter:
    """Write an MCAP file whose chunks end only when :meth:`flush` is called.

    Args:
        stream: a binary file opened for writing (not closed here).
        compression: ``"zstd"``, ``"lz4"`` or ``"none"``.
        level: zstd compression level.

    Examples:
        >>> import io
        >>> w = ChunkWriter(io.BytesIO())
        >>> w.start(profile="", library="doc")
        >>> sid = w.register_schema("Ping", "jsonschema", b"{}")
        >>> cid = w.register_channel("/ping", "json", sid)
        >>> w.add_message(cid, log_time=0, data=b"{}", publish_time=0, sequence=0)
        >>> w.finish()
    """

    def __init__(self, stream: IO[bytes], compression: str = "zstd", level: int = 1) -> None:
        if compression not in ("zstd", "lz4", "none"):
            raise ValueError(f"compression must be zstd, lz4 or none, got {compression!r}")
        self._f = stream
        self._compression = "" if compression == "none" else compression
        self._level = level
        self._zstd = zstandard.ZstdCompressor(level=level, write_checksum=True)
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = defaultdict(int)
        self._start_time: int | None = None
        self._end_time = 0
        self._pos = 0  # bytes written so far
        self._reset_chunk()

    def state(self) -> dict:
        """What another ChunkWriter needs to go on writing this file (see :meth:`resume`).

        Call it between chunks (it flushes the chunk in progress); afterwards only the
        resumed writer may write to the stream. Everything in it pickles.
        """
        self.flush()
        return {
            "compression": self._compression or "none",
            "level": self._level,
            "schemas": list(self._schemas),
            "channels": list(self._channels),
            "chunk_indexes": list(self._chunk_indexes),
            "metadata_indexes": list(self._metadata_indexes),
            "counts": dict(self._counts),
            "start_time": self._start_time,
            "end_time": self._end_time,
            "pos": self._pos,
        }

    @classmethod
    def resume(cls, stream: IO[bytes], state: dict) -> ChunkWriter:
        """A writer that continues, on ``stream`` (positioned at the end of what was written),
        the file whose :meth:`state` was taken: e.g. in a writer process."""
        w = cls(stream, compression=state["compression"], level=state["level"])
        w._schemas, w._channels = list(state["schemas"]), list(state["channels"])
        w._chunk_indexes = list(state["chunk_indexes"])
        w._metadata_indexes = list(state["metadata_indexes"])
        w._counts.update(state["counts"])
        w._start_time, w._end_time, w._pos = state["start_time"], state["end_time"], state["pos"]
        return w

    def _reset_chunk(self) -> None:
        self._chunk_size = 0  # uncompressed bytes in the chunk so far
        self._out: list[bytes] = []  # compressed (or, uncompressed, copied) chunk content
        self._index: dict[int, list[int]] = defaultdict(list)  # channel -> [time, offset, ...]
        self._chunk_times: list[int] = []
        if self._compression == "zstd":
            self._codec = self._zstd.compressobj()
        elif self._compression == "lz4":
            self._codec = lz4.frame.LZ4FrameCompressor(content_checksum=True)
            self._out.append(self._codec.begin())
        self._crc = 0
        self._small: list[bytes] = []  # small parts wait to be fed to the codec together

    def _feed(self, part) -> None:
        # Each codec call releases and retakes the GIL; batching the small parts (message
        # heads, JSON) keeps that to about one call per frame, which matters under a busy GIL.
        if len(part) < _SMALL:
            self._small.append(bytes(part))
            return
        self._feed_small()
        self._compress(part)

    def _feed_small(self) -> None:
        if self._small:
            self._compress(b"".join(self._small))
            self._small.clear()

    def _compress(self, part) -> None:
        if self._compression:
            out = self._codec.compress(part)  # copies into the codec's window
            if out:
                self._out.append(out)
        else:
            self._out.append(bytes(part))  # the caller may reuse its buffer
            self._crc = zlib.crc32(part, self._crc)

    def _write(self, data: bytes) -> None:
        self._f.write(data)
        self._pos += len(data)

    def _record(self, record) -> int:
        """Write one top-level record now; returns its offset."""
        b = RecordBuilder()
        record.write(b)
        offset = self._pos
        self._write(b.end())
        return offset

    def start(self, profile: str = "", library: str = "steer-torchrl") -> None:
        """Write the magic bytes and the Header record."""
        self._write(MAGIC)
        self._record(Header(profile=profile, library=library))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._record(schema)
        return schema.id

    def register_channel(
        self,
        topic: str,
        message_encoding: str,
        schema_id: int,
        metadata: dict[str, str] | None = None,
    ) -> int:
        channel = Channel(
            id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
            schema_id=schema_id, metadata=metadata or {},
        )  # fmt: skip
        self._channels.append(channel)
        self._record(channel)
        return channel.id

    def add_message(
        self,
        channel_id: int,
        log_time: int,
        data: bytes | Sequence[bytes | memoryview],
        publish_time: int,
        sequence: int = 0,
    ) -> None:
        """Add a message to the current chunk; ``data`` may be a sequence of buffers (joined).

        The payload is consumed at once (compressed, or copied when uncompressed): the caller
        may reuse its buffers as soon as this returns.
        """
        if type(data) is bytes:  # the common case, checked first: this is hot
            parts, size = (data,), len(data)
        else:
            parts = (data,) if isinstance(data, bytearray | memoryview) else data
            size = sum(memoryview(p).nbytes for p in parts)
        self._index[channel_id] += (log_time, self._chunk_size)
        self._feed(
            _MESSAGE_HEAD.pack(
                Opcode.MESSAGE, 22 + size, channel_id, sequence, log_time, publish_time
            )
        )
        for p in parts:
            self._feed(p)
        self._chunk_size += _MESSAGE_HEAD.size + size
        self._chunk_times.append(log_time)
        self._counts[channel_id] += 1

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write a Metadata record (after the chunk in progress, which is flushed first)."""
        self.flush()
        b = RecordBuilder()
        Metadata(name=name, metadata=data).write(b)
        raw = b.end()
        self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(raw), name=name))
        self._write(raw)

    def flush(self) -> None:
        """End the chunk in progress (if any) and hand everything to the OS (no fsync)."""
        if self._chunk_times:
            self._write_chunk()
        self._f.flush()

    def _write_chunk(self) -> None:
        self._feed_small()
        if self._compression:
            self._out.append(self._codec.flush())
        data, crc, usize = b"".join(self._out), self._crc, self._chunk_size
        start, end = min(self._chunk_times), max(self._chunk_times)
        comp = self._compression.encode()
        head = struct.pack(
            "<BQQQQI", Opcode.CHUNK, 40 + len(comp) + len(data), start, end, usize, crc
        )
        chunk_offset = self._pos
        self._write(
            b"".join((head, struct.pack("<I", len(comp)), comp, struct.pack("<Q", len(data)), data))
        )
        index_offset, offsets = self._pos, {}
        parts = []
        for cid, flat in self._index.items():  # MessageIndex records, packed in one go
            offsets[cid] = index_offset + sum(map(len, parts))
            n = len(flat)
            parts.append(
                struct.pack(f"<BQHI{n}Q", Opcode.MESSAGE_INDEX, 6 + 8 * n, cid, 8 * n, *flat)
            )
        index = b"".join(parts)
        self._write(index)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=start, message_end_time=end, chunk_start_offset=chunk_offset,
                chunk_length=index_offset - chunk_offset, message_index_offsets=offsets,
                message_index_length=len(index), compression=self._compression,
                compressed_size=len(data), uncompressed_size=usize,
            )
        )  # fmt: skip
        self._start_time = start if self._start_time is None else min(self._start_time, start)
        self._end_time = max(self._end_time, end)
        self._reset_chunk()

    def finish(self) -> None:
        """Write the last chunk, DataEnd, the summary section and the footer."""
        self.flush()
        self._record(DataEnd(data_section_crc=0))
        summary_start = self._pos
        b, offsets = RecordBuilder(), []
        stats = Statistics(
            message_count=sum(self._counts.values()), schema_count=len(self._schemas),
            channel_count=len(self._channels), attachment_count=0,
            metadata_count=len(self._metadata_indexes), chunk_count=len(self._chunk_indexes),
            message_start_time=self._start_time or 0, message_end_time=self._end_time,
            channel_message_counts=dict(self._counts),
        )  # fmt: skip
        groups = [
            (Opcode.SCHEMA, self._schemas),
            (Opcode.CHANNEL, self._channels),
            (Opcode.STATISTICS, [stats]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
        ]
        for opcode, records in groups:
            group_start = b.count
            for r in records:
                r.write(b)
            offsets.append(
                SummaryOffset(opcode, summary_start + group_start, b.count - group_start)
            )
        offset_start = summary_start + b.count
        for o in offsets:
            o.write(b)
        summary = b.end()
        footer_head = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary))  # the spec's summary CRC
        self._write(summary)
        self._record(
            Footer(summary_start=summary_start, summary_offset_start=offset_start, summary_crc=crc)
        )
        self._write(MAGIC)
        self._f.flush()


# --- protobuf wire helpers (numpy-free: the writer process imports this module alone) --------


def varint(v: int) -> bytes:
    """``v`` (>= 0) as a protobuf base-128 varint."""
    out = bytearray()
    while v > 0x7F:
        out.append((v & 0x7F) | 0x80)
        v >>= 7
    out.append(v)
    return bytes(out)


def raw_image_head(time_ns: int, nbytes: int, prefix: bytes) -> bytes:
    """The fields of a ``foxglove.RawImage`` message before its ``nbytes`` of pixels:
    ``prefix`` (:func:`.mcap_format.raw_image_prefix`), the timestamp and the data length."""
    sec, nsec = divmod(time_ns, 1_000_000_000)
    ts = b"\x08" + varint(sec) + b"\x10" + varint(nsec)
    return prefix + b"\x0a" + varint(len(ts)) + ts + b"\x32" + varint(nbytes)
