"""ChunkedWriter writes what the mcap library's Writer writes, byte for byte, for the same calls."""

from __future__ import annotations

import io
import random
from typing import Any

import pytest
import zstandard
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from d3moe_logs.mcap_writer import ChunkedWriter, worth_compressing


def _calls(seed: int) -> list[tuple[Any, ...]]:
    """A random mix of registrations, messages (out of time order too), attachments and metadata."""
    rnd = random.Random(seed)
    calls: list[tuple[Any, ...]] = [("metadata", "first", {"a": "b"})]
    channels = 0
    for i in range(300):
        r = rnd.random()
        if r < 0.03 or channels == 0:
            calls.append(("schema", f"s{i}", "jsonschema", rnd.randbytes(rnd.randrange(60))))
            calls.append(("channel", f"/t{i}", "json", 1, {"k": str(i)} if rnd.random() < 0.5 else {}))
            channels += 1
        elif r < 0.05:
            calls.append(("attachment", i, 10 * i, f"a{i}.bin", "application/octet-stream", rnd.randbytes(rnd.randrange(3000))))
        elif r < 0.06:
            calls.append(("metadata", f"m{i}", {"i": str(i)}))
        else:
            t = rnd.randrange(10**12)
            data = bytes(rnd.randrange(4) for _ in range(rnd.randrange(4000)))  # compressible
            calls.append(("message", rnd.randrange(1, channels + 1), t, data, t + rnd.randrange(5), rnd.randrange(2**32)))
    return calls


def _with_library(calls: list[tuple[Any, ...]], chunk_size: int, compression: CompressionType) -> bytes:
    out = io.BytesIO()
    w = Writer(out, chunk_size=chunk_size, compression=compression)
    w.start(profile="p", library="test")
    for c in calls:
        if c[0] == "message":
            w.add_message(channel_id=c[1], log_time=c[2], data=c[3], publish_time=c[4], sequence=c[5])
        elif c[0] == "schema":
            w.register_schema(name=c[1], encoding=c[2], data=c[3])
        elif c[0] == "channel":
            w.register_channel(topic=c[1], message_encoding=c[2], schema_id=c[3], metadata=c[4])
        elif c[0] == "attachment":
            w.add_attachment(create_time=c[1], log_time=c[2], name=c[3], media_type=c[4], data=c[5])
        else:
            w.add_metadata(c[1], c[2])
    w.finish()
    return out.getvalue()


def _with_ours(calls: list[tuple[Any, ...]], chunk_size: int, compression: str, max_pending: int, threads: int = 1) -> bytes:
    out = io.BytesIO()
    w = ChunkedWriter(out, chunk_size=chunk_size, compression=compression, max_pending=max_pending, threads=threads)
    w.start(profile="p", library="test")
    for c in calls:
        if c[0] == "message":
            w.add_message(c[1], c[2], c[3], c[4], c[5])
        elif c[0] == "schema":
            w.register_schema(c[1], c[2], c[3])
        elif c[0] == "channel":
            w.register_channel(c[1], c[2], c[3], c[4])
        elif c[0] == "attachment":
            w.add_attachment(c[1], c[2], c[3], c[4], c[5])
        else:
            w.add_metadata(c[1], c[2])
    w.finish()
    return out.getvalue()


@pytest.mark.parametrize(
    ("compression", "library_compression"),
    [("zstd", CompressionType.ZSTD), ("lz4", CompressionType.LZ4), ("", CompressionType.NONE)],
)
@pytest.mark.parametrize("chunk_size", [1, 6000, 1 << 20])
@pytest.mark.parametrize("threads", [1, 3])
def test_chunked_writer_writes_what_the_library_writes(
    compression: str, library_compression: CompressionType, chunk_size: int, threads: int
) -> None:
    """Whatever the worker threads (three compress at once and write in turn), the library's bytes."""
    for seed in range(3):
        calls = _calls(seed)
        want = _with_library(calls, chunk_size, library_compression)
        got = _with_ours(calls, chunk_size, compression, max_pending=1 + seed, threads=threads)
        assert got == want, f"seed {seed}: {len(got)} bytes against {len(want)}"


def test_chunked_writer_output_reads_back_with_crcs() -> None:
    calls = _calls(7)
    data = _with_ours(calls, 5000, "zstd", max_pending=2)
    reader = make_reader(io.BytesIO(data), validate_crcs=True)
    got = [(ch.id, m.log_time, m.publish_time, m.sequence, m.data) for _, ch, m in reader.iter_messages(log_time_order=False)]
    want = [(c[1], c[2], c[4], c[5], c[3]) for c in calls if c[0] == "message"]
    assert got == want
    summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == len(want) and summary.statistics.chunk_count > 10


def test_a_failure_in_the_worker_reaches_the_caller(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(data: bytearray, compression: str, zstd_level: int = 3) -> tuple[bytes, int]:
        raise MemoryError("compressor out of memory")

    monkeypatch.setattr("d3moe_logs.mcap_writer._compress", broken)
    w = ChunkedWriter(io.BytesIO(), chunk_size=10, compression="zstd", max_pending=1)
    w.start()
    cid = w.register_channel("/t", "json", w.register_schema("s", "jsonschema", b""))
    w.add_message(cid, 1, b"{}" * 20, 1)  # fills a chunk: handed to the worker
    with pytest.raises(MemoryError, match="out of memory"):
        w.add_message(cid, 2, b"{}" * 20, 2)  # the next full chunk waits for the first
    w.close()
    # with several workers, the chunks after a failed one are not written, and nothing waits for ever
    out = io.BytesIO()
    w = ChunkedWriter(out, chunk_size=10, compression="zstd", threads=3)
    w.start()
    cid = w.register_channel("/t", "json", w.register_schema("s", "jsonschema", b""))
    head = out.tell()
    with pytest.raises(MemoryError, match="out of memory"):
        for t in range(20):
            w.add_message(cid, t, b"{}" * 20, t)
        w.finish()
    w.close()
    assert out.tell() == head
    with pytest.raises(ValueError, match="compression"):
        ChunkedWriter(io.BytesIO(), compression="gzip")


def test_worth_compressing_tells_entropy_coded_bytes_from_compressible_ones() -> None:
    rnd = random.Random(3)
    noise = rnd.randbytes(1 << 20)  # like JPEG: nothing left to squeeze
    text = b"".join(b'{"x": %d, "y": %d}' % (rnd.randrange(100), rnd.randrange(100)) for _ in range(60000))
    for compression in ("zstd", "lz4"):
        assert not worth_compressing(noise, compression, 1)
        assert worth_compressing(text, compression, 1)
        assert worth_compressing(noise[:1000], compression, 1)  # too small to sample: just compressed
    assert not worth_compressing(text, "", 1)  # no compression asked for
    # a quarter of text among noise still saves well over 5 %: compressed
    mixed = noise[: 3 << 18] + text[: 1 << 18]
    assert worth_compressing(mixed, "zstd", 1)
    assert len(zstandard.compress(mixed, 1)) < 0.9 * len(mixed)


@pytest.mark.parametrize("compression", ["zstd", "lz4"])
def test_store_incompressible_stores_noise_chunks_and_reads_back(compression: str) -> None:
    """Chunks of random bytes are stored (compression "" in the record and the index), chunks of text are
    compressed, and every message reads back, CRC-checked, in one file that holds both."""
    rnd = random.Random(11)
    out = io.BytesIO()
    w = ChunkedWriter(out, chunk_size=1 << 20, compression=compression, threads=2, store_incompressible=True)
    w.start(profile="p", library="test")
    cid = w.register_channel("/t", "raw", w.register_schema("s", "x", b""))
    want = []
    for t in range(48):
        if (t // 8) % 2 == 0:  # 8 messages of 256 KiB fill a chunk: alternate noise and text chunks
            data = rnd.randbytes(1 << 18)
        else:
            data = b"".join(b"%08d," % rnd.randrange(1000) for _ in range((1 << 18) // 9))
        w.add_message(cid, t, data, t)
        want.append(data)
    w.finish()
    reader = make_reader(io.BytesIO(out.getvalue()), validate_crcs=True)
    assert [m.data for _, _, m in reader.iter_messages(log_time_order=True)] == want
    summary = reader.get_summary()
    assert summary is not None
    kinds = [c.compression for c in summary.chunk_indexes]
    assert set(kinds) == {"", compression} and kinds.count("") == w.stored_chunks >= 2
    for c in summary.chunk_indexes:
        if c.compression == "":
            assert c.compressed_size == c.uncompressed_size
        else:
            assert c.compressed_size < 0.95 * c.uncompressed_size
    # without the option, the same calls give the library's bytes (every chunk compressed)
    plain = _with_ours([("schema", "s", "x", b""), ("channel", "/t", "raw", 1, {})] + [
        ("message", 1, t, d, t, 0) for t, d in enumerate(want)
    ], 1 << 20, compression, max_pending=2)
    assert {c.compression for c in make_reader(io.BytesIO(plain)).get_summary().chunk_indexes} == {compression}  # type: ignore[union-attr]
