"""The index pass over an indexed MCAP without decompressing whole chunks.

A PointCloud2 message is a few hundred bytes of header (stamp, frame, fields, sizes) followed by
megabytes of points. The index pass needs only the header, so this reader uses the MCAP summary
(chunk indexes, message indexes) to find each wanted message inside its chunk and decompresses
each chunk only as far as the last byte it needs: for the usual chunk of one cloud, a few
kilobytes instead of the whole cloud. Halving the decompression is what takes the MCAP source
from two full passes to about one.

What it does not do: check chunk CRCs (a CRC needs the whole chunk; the decoding pass checks
them), or parse non-standard PointCloud2 definitions (callers fall back to full deserialisation
when ``parse_cloud_head`` disagrees with the deserialised first cloud)."""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from typing import IO, Any, NamedTuple

# opcode (1) + record length (8) + channel id (2) + sequence (4) + log time (8) + publish time (8)
_MESSAGE_PREFIX = 31
_READ_STEP = 1 << 16
_MESSAGE_OPCODE = 0x05


class RawField(NamedTuple):
    """A PointField as logged, unchecked (the decoder's checks name what is wrong with it)."""

    name: str
    offset: int
    datatype: int
    count: int


class HeadError(ValueError):
    """The bytes are not a standard PointCloud2 head (or too few of them)."""


@dataclass(frozen=True)
class CloudHead:
    """Everything of a PointCloud2 but its points."""

    stamp_ns: int
    frame_id: str
    height: int
    width: int
    fields: tuple[RawField, ...]
    is_bigendian: bool
    point_step: int
    row_step: int
    data_length: int

    @classmethod
    def of(cls, msg: Any) -> "CloudHead":
        """From a deserialised message."""
        fields = tuple(RawField(str(f.name), int(f.offset), int(f.datatype), int(f.count)) for f in msg.fields)
        stamp = msg.header.stamp
        return cls(int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec), msg.header.frame_id, int(msg.height), int(msg.width),
                   fields, bool(msg.is_bigendian), int(msg.point_step), int(msg.row_step), len(msg.data))


class _Cursor:
    """Reads CDR (aligned, either byte order, offsets after the 4-byte encapsulation) or ROS 1
    (packed little endian) primitives."""

    def __init__(self, data: bytes, encoding: str) -> None:
        self.data = data
        if encoding == "cdr":
            if len(data) < 4 or data[0] != 0 or data[1] not in (0, 1):
                raise HeadError("not plain CDR (encapsulation)")
            self.order, self.base, self.aligned = ("<" if data[1] == 1 else ">"), 4, True
        else:
            self.order, self.base, self.aligned = "<", 0, False
        self.pos = self.base

    def _take(self, fmt: str, size: int) -> int:
        if self.aligned:
            self.pos += (-(self.pos - self.base)) % size
        end = self.pos + size
        if end > len(self.data):
            raise HeadError("short")
        (value,) = struct.unpack_from(self.order + fmt, self.data, self.pos)
        self.pos = end
        return value

    def u8(self) -> int:
        return self._take("B", 1)

    def u32(self) -> int:
        return self._take("I", 4)

    def i32(self) -> int:
        return self._take("i", 4)

    def string(self) -> str:
        length = self.u32()
        end = self.pos + length
        if end > len(self.data) or length > 1 << 16:
            raise HeadError("short")
        raw = self.data[self.pos : end]
        self.pos = end
        return (raw[:-1] if self.aligned and raw.endswith(b"\0") else raw).decode("utf-8", "replace")


def parse_cloud_head(data: bytes, encoding: str) -> CloudHead:
    """The head of a ``sensor_msgs/PointCloud2`` payload in ``cdr`` or ``ros1`` encoding; raises
    ``HeadError`` when the bytes end before the data length."""
    c = _Cursor(data, encoding)
    if encoding == "ros1":
        c.u32()  # seq
        sec, nsec = c.u32(), c.u32()
    else:
        sec, nsec = c.i32(), c.u32()
    frame_id = c.string()
    height, width = c.u32(), c.u32()
    count = c.u32()
    if count > 1024:
        raise HeadError(f"{count} fields")
    fields = []
    for _ in range(count):
        name = c.string()
        fields.append(RawField(name, c.u32(), c.u8(), c.u32()))
    is_bigendian = bool(c.u8())
    point_step, row_step = c.u32(), c.u32()
    data_length = c.u32()
    return CloudHead(sec * 1_000_000_000 + nsec, frame_id, height, width, tuple(fields), is_bigendian, point_step, row_step, data_length)


@dataclass(frozen=True)
class ChunkHead:
    uncompressed_size: int
    crc: int
    compression: str
    compressed_size: int
    data_start: int  # file offset of the compressed records


def read_chunk_head(stream: IO[bytes], chunk_start: int) -> ChunkHead:
    """The fields of a Chunk record before its data; leaves ``stream`` at the data."""
    stream.seek(chunk_start + 1 + 8 + 8 + 8)  # opcode, length, message start and end time
    uncompressed_size, crc, name_length = struct.unpack("<QII", stream.read(16))
    compression = stream.read(name_length).decode()
    (compressed_size,) = struct.unpack("<Q", stream.read(8))
    return ChunkHead(uncompressed_size, crc, compression, compressed_size, stream.tell())


class _ChunkPrefix:
    """The first bytes of one chunk's records, decompressed only as far as asked."""

    def __init__(self, stream: IO[bytes], chunk_start: int) -> None:
        head = read_chunk_head(stream, chunk_start)
        self.uncompressed_size, self.compression, self.compressed_size = head.uncompressed_size, head.compression, head.compressed_size
        self.stream, self.start, self.read_compressed = stream, head.data_start, 0
        self.buffer = bytearray()
        if self.compression == "zstd":
            import zstandard

            self.decompressor: Any = zstandard.ZstdDecompressor().decompressobj()
        elif self.compression == "lz4":
            import lz4.frame

            self.decompressor = lz4.frame.LZ4FrameDecompressor()
        elif self.compression != "":
            raise HeadError(f"unknown chunk compression '{self.compression}'")

    def read(self, start: int, end: int) -> bytes:
        """Bytes ``start:end`` of the records (fewer when the chunk is shorter)."""
        end = min(end, self.uncompressed_size)
        while len(self.buffer) < end and self.read_compressed < self.compressed_size:
            step = min(_READ_STEP if self.compression else end - len(self.buffer), self.compressed_size - self.read_compressed)
            self.stream.seek(self.start + self.read_compressed)
            block = self.stream.read(step)
            if not block:
                raise HeadError("chunk ends early")
            self.read_compressed += len(block)
            self.buffer += self.decompressor.decompress(block) if self.compression else block
        return bytes(self.buffer[start:end])


@dataclass(frozen=True)
class MessageHead:
    channel_id: int
    log_time: int
    data: bytes  # the payload, or its first ``head_bytes`` when the channel asked for a prefix
    complete: bool


def _message_index(stream: IO[bytes], offset: int) -> list[tuple[int, int]]:
    stream.seek(offset + 1 + 8 + 2)  # opcode, length, channel id
    (length,) = struct.unpack("<I", stream.read(4))
    raw = stream.read(length)
    return [struct.unpack_from("<QQ", raw, i) for i in range(0, len(raw) - len(raw) % 16, 16)]


def iter_heads(stream: IO[bytes], summary: Any, prefix_bytes: dict[int, int | None]) -> Iterator[MessageHead]:
    """The messages of the channels in ``prefix_bytes`` in log-time order (ties by position, as
    the mcap reader orders them): the whole payload for a channel mapped to None, the first N
    bytes for one mapped to N."""
    wanted = []
    for chunk in summary.chunk_indexes:
        for channel_id, index_offset in chunk.message_index_offsets.items():
            if channel_id in prefix_bytes:
                wanted.extend((log_time, chunk.chunk_start_offset, offset, channel_id) for log_time, offset in _message_index(stream, index_offset))
    wanted.sort()
    chunk_start, chunk = None, None
    for log_time, start, offset, channel_id in wanted:  # a chunk revisited (chunks overlapping in time) is re-read
        if start != chunk_start:
            chunk_start, chunk = start, _ChunkPrefix(stream, start)
        record = chunk.read(offset, offset + _MESSAGE_PREFIX)
        if len(record) < _MESSAGE_PREFIX or record[0] != _MESSAGE_OPCODE:
            raise HeadError("a message index entry does not point at a message")
        (length,) = struct.unpack_from("<Q", record, 1)
        payload_length = length - (_MESSAGE_PREFIX - 9)
        limit = prefix_bytes[channel_id]
        take = payload_length if limit is None else min(limit, payload_length)
        payload_start = offset + _MESSAGE_PREFIX
        data = chunk.read(payload_start, payload_start + take)
        yield MessageHead(channel_id, log_time, data, complete=take == payload_length)


# --- The decoding pass: whole chunks, decompressed a chunk ahead ---------------------------------


def chunks_in_time_order(summary: Any, channel_ids: set[int]) -> list[Any] | None:
    """The chunks holding ``channel_ids`` in file order, when they do not overlap in time (so
    chunk after chunk, each sorted by log time, is log-time order); None when they overlap."""
    chunks = sorted((c for c in summary.chunk_indexes if channel_ids & set(c.message_index_offsets)),
                    key=lambda c: (c.message_start_time, c.chunk_start_offset))
    for before, after in zip(chunks, chunks[1:]):
        if after.message_start_time < before.message_end_time or after.chunk_start_offset < before.chunk_start_offset:
            return None
    return chunks


class ChunkError(ValueError):
    """A chunk that fails its CRC or does not parse."""


def read_chunk(stream: IO[bytes], chunk_index: Any) -> bytes:
    """One chunk's records, decompressed and checked against the chunk's CRC."""
    import zlib

    head = read_chunk_head(stream, chunk_index.chunk_start_offset)
    uncompressed_size, crc, compression, size = head.uncompressed_size, head.crc, head.compression, head.compressed_size
    data = stream.read(size)
    if len(data) != size:
        raise ChunkError(f"chunk at byte {chunk_index.chunk_start_offset} is cut short")
    if compression == "zstd":
        import zstandard

        records = zstandard.ZstdDecompressor().decompress(data, max_output_size=uncompressed_size)
    elif compression == "lz4":
        import lz4.frame

        records = lz4.frame.decompress(data)
    elif compression == "":
        records = data
    else:
        raise ChunkError(f"unknown chunk compression '{compression}'")
    if len(records) != uncompressed_size:
        raise ChunkError(f"chunk at byte {chunk_index.chunk_start_offset} decompresses to {len(records)} bytes, not {uncompressed_size}")
    if crc != 0 and zlib.crc32(records) != crc:
        raise ChunkError(f"chunk at byte {chunk_index.chunk_start_offset} fails its CRC (corrupt)")
    return records


def chunk_messages(records: bytes, channel_ids: set[int]) -> list[tuple[int, int, memoryview]]:
    """(log time, channel id, payload) of the wanted messages of one chunk, in log-time order
    (ties in file order); payloads are views into ``records``, not copies."""
    view, found, pos, end = memoryview(records), [], 0, len(records)
    while pos + 9 <= end:
        opcode = records[pos]
        (length,) = struct.unpack_from("<Q", records, pos + 1)
        body = pos + 9
        if body + length > end:
            raise ChunkError("a record runs past the end of its chunk")
        if opcode == _MESSAGE_OPCODE:
            channel_id, _sequence, log_time = struct.unpack_from("<HIQ", records, body)
            if channel_id in channel_ids:
                found.append((log_time, len(found), channel_id, view[body + 22 : body + length]))
        pos = body + length
    found.sort(key=lambda m: (m[0], m[1]))
    return [(log_time, channel_id, payload) for log_time, _, channel_id, payload in found]
