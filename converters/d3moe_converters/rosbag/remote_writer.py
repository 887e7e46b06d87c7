"""A ``LogWriter`` in a forked child process, fed over a pipe in batches.

Reading a bag through rosbags and building the keyframes keeps one core busy; writing (framing, chunk
compression, checksums) in a child keeps that work off it. On the benchmark bag this is ~7 % faster than
writing in process with :class:`~d3moe_logs.mcap_writer.ChunkedWriter` alone (2.72 against 2.94 s). The
child owns a real :class:`d3moe_logs.writer.LogWriter`, so the file is written exactly as in
process (temporary file beside the target, renamed into place on success, removed on failure).

:class:`RemoteLogWriter` has the methods the converter and ``logbuild.write_frame`` call. Schema and channel
ids are the caller's own keys; the child maps them to the file's. Only for ``fork`` platforms (Linux):
:func:`remote_available` says so, and the converter writes in process otherwise.
"""

from __future__ import annotations

import multiprocessing as mp
import sys
from pathlib import Path
from typing import Any

from d3moe_logs.errors import D3moeError
from d3moe_logs.metadata import LogMetadata
from d3moe_logs.writer import LogWriter, MessageSink

BATCH_BYTES = 4 * 1024 * 1024
BATCH_OPS = 1024


def remote_available() -> bool:
    return sys.platform.startswith("linux") and "fork" in mp.get_all_start_methods()


def _serve(conn: Any, target: str, metadata: LogMetadata | None, compression: str) -> None:
    """The child: apply batches of operations to a LogWriter until END (close) or ABORT."""
    w = LogWriter(target, metadata=metadata, compression=compression)
    try:
        w.__enter__()
        sids: dict[int, int] = {}
        cids: dict[int, int] = {}
        while True:
            for op in conn.recv():
                kind = op[0]
                if kind == "M":
                    w.write(cids[op[1]], op[4], log_time_ns=op[2], publish_time_ns=op[3])
                elif kind == "S":
                    sids[op[1]] = w.schema_id(op[2], op[3], op[4])
                elif kind == "C":
                    cids[op[1]] = w.channel_id(op[2], sids[op[3]], op[4], op[5])
                elif kind == "MD":
                    w.add_metadata(op[1], op[2])
                elif kind == "A":
                    w.add_attachment(op[1], op[2], media_type=op[3], log_time_ns=op[4], create_time_ns=op[5])
                elif kind == "END":
                    w.close()
                    conn.send(("OK", w.messages_written, w.bytes_in_messages))
                    return
                elif kind == "ABORT":
                    w.abort()
                    return
    except BaseException as exc:  # reported to the parent, which raises it as one clear error
        w.abort()
        try:
            conn.send(("ERR", f"{type(exc).__name__}: {exc}"))
        except OSError:
            pass


class RemoteLogWriter(MessageSink):
    """Same calls as ``LogWriter`` (as a context manager); the writing happens in a child process."""

    def __init__(self, target: str | Path, *, metadata: LogMetadata | None, compression: str = "zstd") -> None:
        super().__init__()
        self._target = str(target)
        ctx = mp.get_context("fork")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, self._target, metadata, compression), daemon=True)
        self._proc.start()
        child.close()
        self._ops: list[tuple[Any, ...]] = []
        self._pending = 0
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._channels: dict[tuple[str, int, str, tuple[tuple[str, str], ...]], int] = {}
        self._closed = False
        self.messages_written = 0
        self.bytes_in_messages = 0

    # -- lifecycle -------------------------------------------------------------------------------
    def __enter__(self) -> RemoteLogWriter:
        return self

    def _send(self) -> None:
        if not self._ops:
            return
        try:
            self._conn.send(self._ops)
        except OSError:
            self._fail()
        self._ops = []
        self._pending = 0

    def _op(self, op: tuple[Any, ...], size: int = 0) -> None:
        self._ops.append(op)
        self._pending += size
        if self._pending >= BATCH_BYTES or len(self._ops) >= BATCH_OPS:
            self._send()

    def _fail(self) -> None:
        msg = "the writer process stopped"
        try:
            if self._conn.poll(5):
                reply = self._conn.recv()
                if reply[0] == "ERR":
                    msg = reply[1]
        except (OSError, EOFError):
            pass
        self._closed = True
        self._proc.join(5)
        raise D3moeError(f"{self._target}: writing failed ({msg})")

    def close(self) -> None:
        if self._closed:
            return
        self._ops.append(("END",))
        self._send()
        try:
            reply = self._conn.recv()
        except (OSError, EOFError):
            self._fail()
        self._closed = True
        self._proc.join()
        if reply[0] != "OK":
            raise D3moeError(f"{self._target}: writing failed ({reply[1]})")
        self.messages_written, self.bytes_in_messages = int(reply[1]), int(reply[2])

    def abort(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._conn.send([("ABORT",)])
        except OSError:
            pass
        self._proc.join(10)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join()

    # -- registration ----------------------------------------------------------------------------
    def schema_id(self, name: str, encoding: str, data: bytes) -> int:
        key = (name, encoding, data)
        sid = self._schemas.get(key)
        if sid is None:
            sid = len(self._schemas) + 1
            self._schemas[key] = sid
            self._op(("S", sid, name, encoding, data), len(data))
        return sid

    def channel_id(self, topic: str, schema_id: int, message_encoding: str, metadata: dict[str, str] | None = None) -> int:
        key = (topic, schema_id, message_encoding, tuple(sorted((metadata or {}).items())))
        cid = self._channels.get(key)
        if cid is None:
            cid = len(self._channels) + 1
            self._channels[key] = cid
            self._op(("C", cid, topic, schema_id, message_encoding, dict(metadata or {})))
        return cid

    # -- messages --------------------------------------------------------------------------------
    def write(self, channel_id: int, data: bytes, *, log_time_ns: int, publish_time_ns: int | None = None, sequence: int = 0) -> None:
        t = int(log_time_ns)
        self._op(("M", channel_id, t, t if publish_time_ns is None else int(publish_time_ns), data), len(data))

    def add_metadata(self, name: str, record: dict[str, str]) -> None:
        self._op(("MD", name, dict(record)))

    def add_attachment(self, name: str, data: bytes, *, media_type: str, log_time_ns: int, create_time_ns: int | None = None) -> None:
        t = int(log_time_ns)
        self._op(("A", name, data, media_type, t, t if create_time_ns is None else int(create_time_ns)), len(data))
