"""An MCAP writer that compresses and writes chunks beside the caller.

``mcap.writer.Writer`` (the mcap library's) frames every message through a dataclass and a seeking
``BytesIO``, and compresses each full chunk in the calling thread. For image-heavy logs the compression is
most of the work and the framing most of the rest, so a converter's own work waits on both.
:class:`ChunkedWriter` takes the same calls and writes the same file, byte for byte (the library's defaults:
chunk, message, attachment and metadata indexes, statistics, summary offsets, chunk and summary CRCs, no
data-section CRC; ``test_chunked_writer_writes_what_the_library_writes``), but

- a message record is framed with one ``struct.pack`` into a ``bytearray`` (the record layout of the MCAP
  specification: opcode, length, channel id, sequence, log time, publish time, data);
- a full chunk is compressed, checksummed and written in a worker thread (zstd, lz4, CRC32 and the write
  system call release the GIL) while the next chunk fills; with ``threads`` > 1 several chunks are
  compressed at once, and written in order; at most ``max_pending`` of them wait, so memory stays at a few
  chunks;
- optionally (``store_incompressible``, what ``LogWriter`` asks for), a chunk that compression would barely
  shrink is written uncompressed: then the file is no longer the library's byte for byte.

Message index records are packed the same way; every other record is serialised by the mcap library's own
record classes.
"""

from __future__ import annotations

import struct
import threading
import zlib
from collections import defaultdict, deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import IO

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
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
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time
_MESSAGE_FIXED = _MESSAGE_HEAD.size - 9  # the record's own bytes before the data
_CHUNK_HEAD = struct.Struct("<QQQI")  # message start time, end time, uncompressed size, uncompressed CRC
COMPRESSIONS = ("zstd", "lz4", "")
_SLACK = 256 * 1024  # beyond the chunk size, so a chunk's last message rarely needs the buffer grown
_KEEP_BUFFER_BYTES = 64 * 1024 * 1024  # a buffer grown past this (one huge message) is not kept
# store_incompressible: a chunk whose samples compress to more than STORED_RATIO of their size is written as it is
PROBES = 4
PROBE_BYTES = 64 * 1024
STORED_RATIO = 0.95


def _compressed(data: memoryview | bytes, compression: str, zstd_level: int) -> bytes | memoryview:
    if compression == "zstd":
        import zstandard

        return zstandard.compress(data, zstd_level)
    if compression == "lz4":
        import lz4.frame  # type: ignore[import-not-found, unused-ignore]

        return lz4.frame.compress(data)
    return data  # written as it is, before its buffer is used again


def _compress(data: memoryview, compression: str, zstd_level: int = 3) -> tuple[bytes | memoryview, int]:
    """(compressed bytes, CRC32 of the uncompressed bytes): the worker thread's job."""
    return _compressed(data, compression, zstd_level), zlib.crc32(data)


def worth_compressing(data: memoryview | bytes, compression: str, zstd_level: int = 3) -> bool:
    """Whether ``compression`` is likely to save at least ``1 - STORED_RATIO`` of ``data`` (a chunk), judged from
    ``PROBES`` samples of ``PROBE_BYTES`` spread over it, each compressed alone (a few per cent of compressing
    it all). Camera JPEGs, the bulk of a driving log, are already entropy-coded: zstd level 1 saves 1-3 % of
    them at ~600 MB/s on this project's 2-core machine, a core's work for nothing. (The idea is the "early
    abort" that file-system compressors use; a sample compresses a little worse than the whole chunk would,
    which only errs towards storing.) A chunk no larger than its samples is always compressed."""
    n = len(data)
    if not compression or n <= PROBES * PROBE_BYTES:
        return bool(compression)
    step = n // PROBES
    view = memoryview(data)
    sampled = packed = 0
    for i in range(PROBES):
        at = i * step + (step - PROBE_BYTES) // 2
        packed += len(_compressed(view[at : at + PROBE_BYTES], compression, zstd_level))
        sampled += PROBE_BYTES
    return packed < STORED_RATIO * sampled


@dataclass
class _Chunk:
    """A chunk being filled: its records (the first ``size`` bytes of ``buf``), message time range and
    per-channel message index."""

    buf: bytearray
    size: int = 0
    messages: int = 0
    start_time: int = 0
    end_time: int = 0
    index: dict[int, list[tuple[int, int]]] = field(default_factory=dict)


@dataclass
class _Pending:
    """A full chunk being compressed and written by the worker."""

    chunk: _Chunk
    result: Future[None]


class ChunkedWriter:
    """Writes one MCAP file to ``stream``: ``start``, registrations and messages, ``finish``.

    The calls and their meaning are those of ``mcap.writer.Writer`` (ids are 1, 2, ... in registration order).
    ``finish`` does not close the stream. Call ``close`` (or ``finish``) to stop the worker thread.
    ``zstd_level``: 3 is the library's (python-zstandard's default). ``threads``: worker threads that compress
    chunks (each then waits its turn to write); ``max_pending`` is at least as many. ``store_incompressible``:
    a chunk that :func:`worth_compressing` says would shrink by less than 5 % (or that compresses to more than
    95 % of its size after all) is written uncompressed -- its Chunk record and index say so (``compression``
    ""), as the MCAP specification lets every chunk choose -- so the file is then no longer the library's
    byte for byte.
    """

    def __init__(
        self,
        stream: IO[bytes],
        *,
        chunk_size: int = 1024 * 1024,
        compression: str = "zstd",
        max_pending: int = 2,
        zstd_level: int = 3,
        threads: int = 1,
        store_incompressible: bool = False,
    ) -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
        self._zstd_level = zstd_level
        threads = max(1, threads)
        self._stream = stream
        self._pos = stream.tell() if stream.seekable() else 0
        self._chunk_size = chunk_size
        self._compression = compression
        self._store_incompressible = store_incompressible
        self.stored_chunks = 0  # chunks written uncompressed by store_incompressible
        self._max_pending = max(max_pending, threads)
        self._free: list[bytearray] = []  # buffers of written chunks, filled again (see _new_chunk)
        self._chunk = self._new_chunk()
        self._pending: deque[_Pending] = deque()
        self._worker_failed = False
        self._pool: ThreadPoolExecutor | None = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="mcap-chunk")
        self._turn = threading.Condition()  # chunks are written in the order they were sealed (_chunks)
        self._next_to_write = 0
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: defaultdict[int, int] = defaultdict(int)
        self._messages = 0
        self._start_time = 0
        self._end_time = 0
        self._chunks = 0
        self._attachments = 0
        self._metadata = 0

    # -- output ------------------------------------------------------------------------------------
    def _out(self, data: bytes | bytearray | memoryview) -> None:
        self._stream.write(data)
        self._pos += len(data)

    def _record(self, *records: Header | Schema | Channel | Attachment | Metadata | DataEnd) -> int:
        """Write records outside any chunk; returns the length written."""
        rb = RecordBuilder()
        for r in records:
            r.write(rb)
        data = rb.end()
        self._out(data)
        return len(data)

    # -- lifecycle ---------------------------------------------------------------------------------
    def start(self, profile: str = "", library: str = "") -> None:
        self._out(MAGIC)
        self._record(Header(profile=profile, library=library))

    def close(self) -> None:
        """Stop the worker thread (what is not yet written is dropped)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def finish(self) -> None:
        """Write the last chunk, the summary and the footer; the stream stays open."""
        self._seal()
        self._write_pending(0)
        self.close()
        self._record(DataEnd(data_section_crc=0))
        summary_start = self._pos
        summary = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: list[Schema] | list[Channel] | list[Statistics] | list[ChunkIndex]
                  | list[AttachmentIndex] | list[MetadataIndex]) -> None:
            begin = summary.count
            for r in records:
                r.write(summary)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + begin, group_length=summary.count - begin))

        stats = Statistics(
            attachment_count=self._attachments,
            channel_count=len(self._channels),
            channel_message_counts=self._counts,
            chunk_count=self._chunks,
            message_count=self._messages,
            metadata_count=self._metadata,
            message_start_time=self._start_time,
            message_end_time=self._end_time,
            schema_count=len(self._schemas),
        )
        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + summary.count
        for o in offsets:
            o.write(summary)
        data = summary.end()
        footer_start = 0 if not data else summary_start
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, footer_start, summary_offset_start), zlib.crc32(data))
        self._out(data)
        rb = RecordBuilder()
        Footer(summary_start=footer_start, summary_offset_start=summary_offset_start, summary_crc=crc).write(rb)
        self._out(rb.end())
        self._out(MAGIC)

    # -- registration ------------------------------------------------------------------------------
    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, data=data, encoding=encoding, name=name)
        self._schemas.append(schema)
        self._add_to_chunk(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str] | None = None) -> int:
        channel = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata or {}),
        )
        self._channels.append(channel)
        self._add_to_chunk(channel)
        return channel.id

    def _add_to_chunk(self, record: Schema | Channel) -> None:
        rb = RecordBuilder()
        record.write(rb)
        self._append(rb.end())
        self._maybe_seal()

    # -- messages ----------------------------------------------------------------------------------
    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        if self._messages == 0:
            self._start_time = log_time
        elif log_time < self._start_time:
            self._start_time = log_time
        if log_time > self._end_time:
            self._end_time = log_time
        self._counts[channel_id] += 1
        self._messages += 1
        chunk = self._chunk
        if chunk.messages == 0:
            chunk.start_time = chunk.end_time = log_time
        else:
            if log_time < chunk.start_time:
                chunk.start_time = log_time
            if log_time > chunk.end_time:
                chunk.end_time = log_time
        chunk.messages += 1
        entries = chunk.index.get(channel_id)
        if entries is None:
            entries = chunk.index[channel_id] = []
        at = chunk.size
        entries.append((log_time, at))
        n = len(data)
        end = at + _MESSAGE_HEAD.size + n
        if end > len(chunk.buf):
            self._grow(end)
        buf = chunk.buf
        _MESSAGE_HEAD.pack_into(buf, at, Opcode.MESSAGE, _MESSAGE_FIXED + n, channel_id, sequence, log_time, publish_time)
        buf[end - n : end] = data
        chunk.size = end
        if end > self._chunk_size:
            self._seal()

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
        self._write_pending(0)  # the records in the order the library writes them: finished chunks first
        offset = self._pos
        self._attachments += 1
        length = self._record(Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type, data=data))
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=offset,
                length=length,
                create_time=create_time,
                log_time=log_time,
                data_size=len(data),
                name=name,
                media_type=media_type,
            )
        )

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._write_pending(0)
        offset = self._pos
        self._metadata += 1
        length = self._record(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    # -- chunks ------------------------------------------------------------------------------------
    def _new_chunk(self) -> _Chunk:
        """A chunk in a reused buffer: a fresh one for every chunk would be page-faulted in again each time,
        which for image logs costs as much as copying the bytes."""
        return _Chunk(self._free.pop() if self._free else bytearray(self._chunk_size + _SLACK))

    def _grow(self, size: int) -> None:
        chunk = self._chunk
        buf = bytearray(max(size, 2 * len(chunk.buf)))
        buf[: chunk.size] = memoryview(chunk.buf)[: chunk.size]
        chunk.buf = buf

    def _append(self, data: bytes) -> None:
        chunk = self._chunk
        end = chunk.size + len(data)
        if end > len(chunk.buf):
            self._grow(end)
        chunk.buf[chunk.size : end] = data
        chunk.size = end

    def _maybe_seal(self) -> None:
        if self._chunk.size > self._chunk_size:
            self._seal()

    def _seal(self) -> None:
        """Hand the chunk being filled to the worker (a chunk without messages is kept, as the library does)."""
        chunk = self._chunk
        if chunk.messages == 0:
            return
        if self._pool is None:
            raise RuntimeError("the MCAP writer is closed")
        self._write_pending(self._max_pending - 1)
        self._pending.append(_Pending(chunk, self._pool.submit(self._compress_and_write, chunk, self._chunks)))
        self._chunk = self._new_chunk()
        self._chunks += 1

    def _compress_and_write(self, chunk: _Chunk, seq: int) -> None:
        """A worker's job: compress the ``seq``-th full chunk, then, when every earlier one is written, write it
        with its message indexes. The caller writes nothing else while any chunk is pending
        (:meth:`_write_pending`), so the file is the same as if the caller wrote them; the write's time in the
        kernel (most of it, for uncompressed image logs) is spent beside the caller too. Once a chunk fails,
        none after it is written."""
        try:
            if not self._worker_failed:
                data = memoryview(chunk.buf)[: chunk.size]
                kind = self._compression
                if self._store_incompressible and not worth_compressing(data, kind, self._zstd_level):
                    kind = ""
                compressed, crc = _compress(data, kind, self._zstd_level)
                if kind and self._store_incompressible and len(compressed) > STORED_RATIO * chunk.size:
                    kind, compressed = "", data
            with self._turn:
                while self._next_to_write != seq and not self._worker_failed:
                    self._turn.wait()
            if not self._worker_failed:
                self._write_chunk(chunk, kind, compressed, crc)
                if kind != self._compression:
                    self.stored_chunks += 1
                del compressed  # (for no compression, a view of the buffer)
        except BaseException:
            self._worker_failed = True
            raise
        finally:
            with self._turn:
                if self._next_to_write == seq:
                    self._next_to_write = seq + 1
                self._turn.notify_all()

    def _write_pending(self, keep: int) -> None:
        """Wait until at most ``keep`` full chunks are still being compressed and written, oldest first."""
        while len(self._pending) > keep:
            p = self._pending.popleft()
            p.result.result()  # re-raises what failed in the worker
            if len(p.chunk.buf) <= _KEEP_BUFFER_BYTES:
                self._free.append(p.chunk.buf)

    def _write_chunk(self, chunk: _Chunk, compression: str, compressed: bytes | memoryview, crc: int) -> None:
        start = self._pos
        kind = compression.encode()
        body = _CHUNK_HEAD.size + 4 + len(kind) + 8 + len(compressed)
        self._out(
            struct.pack("<BQ", Opcode.CHUNK, body)
            + _CHUNK_HEAD.pack(chunk.start_time, chunk.end_time, chunk.size, crc)
            + struct.pack("<I", len(kind))
            + kind
            + struct.pack("<Q", len(compressed))
        )
        self._out(compressed)
        chunk_length = self._pos - start
        index_start = self._pos
        parts: list[bytes] = []
        offsets: dict[int, int] = {}
        at = index_start
        for channel_id, entries in chunk.index.items():
            # a MessageIndex record: opcode, length, channel id, the entries' byte length, (log time, offset)...
            n = 16 * len(entries)
            offsets[channel_id] = at
            flat = [v for entry in entries for v in entry]
            parts.append(struct.pack(f"<BQHI{2 * len(entries)}Q", Opcode.MESSAGE_INDEX, 6 + n, channel_id, n, *flat))
            at += 15 + n
        data = b"".join(parts)
        self._out(data)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=chunk.start_time,
                message_end_time=chunk.end_time,
                chunk_start_offset=start,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=len(data),
                compression=compression,
                compressed_size=len(compressed),
                uncompressed_size=chunk.size,
            )
        )
