"""Keyframe messages made in one process and written in another: a ``MessageSink`` that records, and its replay.

With ``RosbagOptions.writer_process``, pass 2 of the ROS converter runs in a forked child that opens the bag
itself, copies every message and writes the file, while the parent makes each keyframe's own messages (ego
state, agents, tf, markers, style pool) and sends them over a pipe as the operations a
:class:`RecordingSink` recorded. The child's :class:`Replayer` applies them to its ``LogWriter`` at the
keyframe's place in the stream. Schemas and channels are registered in the order a single process would
register them, so the file is the same either way (``test_writer_process_and_in_process_write_the_same_log``).
Image bytes never cross the pipe: the child has them from its own read of the bag.
"""

from __future__ import annotations

import multiprocessing as mp
import sys
from typing import Any

from d3moe_logs.writer import MessageSink

Op = tuple[Any, ...]


def fork_available() -> bool:
    return sys.platform.startswith("linux") and "fork" in mp.get_all_start_methods()


class RecordingSink(MessageSink):
    """Records registrations and messages as operations; :meth:`take` hands out those made since the last call.

    Ids are this sink's own (1, 2, ... per kind); a :class:`Replayer` maps them to the real writer's."""

    def __init__(self) -> None:
        super().__init__()
        self._ops: list[Op] = []

    def take(self) -> list[Op]:
        ops, self._ops = self._ops, []
        return ops

    def close(self) -> None:  # nothing to finish: the operations are the output
        pass

    def abort(self) -> None:
        self._ops = []

    def _register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        self._ops.append(("S", sid, name, encoding, data))
        return sid

    def _register_channel(self, topic: str, schema_id: int, message_encoding: str, metadata: dict[str, str]) -> int:
        cid = len(self._channels) + 1
        self._ops.append(("C", cid, topic, schema_id, message_encoding, metadata))
        return cid

    def write(self, channel_id: int, data: bytes, *, log_time_ns: int, publish_time_ns: int | None = None, sequence: int = 0) -> None:
        t = int(log_time_ns)
        self._ops.append(("M", channel_id, data, t, t if publish_time_ns is None else int(publish_time_ns), sequence))


class Replayer:
    """Applies a :class:`RecordingSink`'s operations to a real writer, in order."""

    def __init__(self, writer: MessageSink) -> None:
        self._w = writer
        self._sids: dict[int, int] = {}
        self._cids: dict[int, int] = {}

    def apply(self, ops: list[Op]) -> None:
        w = self._w
        for op in ops:
            if op[0] == "M":
                w.write(self._cids[op[1]], op[2], log_time_ns=op[3], publish_time_ns=op[4], sequence=op[5])
            elif op[0] == "S":
                self._sids[op[1]] = w.schema_id(op[2], op[3], op[4])
            elif op[0] == "C":
                self._cids[op[1]] = w.channel_id(op[2], self._sids[op[3]], op[4], op[5])
            else:
                raise ValueError(f"unknown recorded operation {op[0]!r}")
