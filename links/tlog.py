"""MAVLink telemetry log (.tlog) writer, in the format MAVProxy and pymavlink's tools read.

A .tlog is a bare sequence of records: an 8-byte big-endian microsecond UNIX timestamp followed
by one raw MAVLink frame. Inside an event loop the records of one loop pass are written together,
as soon as the callbacks of that pass (a telemetry burst, a tick's setpoints) have returned: one
system call per record cost 6.5 us on the path from the solve to the last of 50 setpoints. A
crash loses at most what that one pass received; nothing already written is ever lost.
"""

from __future__ import annotations

import asyncio
import struct
import time
from pathlib import Path
from typing import BinaryIO

_STAMP = struct.Struct(">Q")
TLOG_RECORD = _STAMP.size  # bytes a record adds to its frame (links.budget counts the same)


class TlogWriter:
    """Append raw MAVLink frames (sent and received) to a .tlog file."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO | None = open(self.path, "ab", buffering=0)  # noqa: SIM115
        self._pending: list[bytes] = []  # this loop pass's records (a flush is scheduled)
        self.records = 0

    def write(self, frame: bytes, timestamp: float | None = None) -> None:
        if self._file is None or not frame:
            return
        record = _STAMP.pack(int((time.time() if timestamp is None else timestamp) * 1e6)) + bytes(frame)
        self.records += 1
        if self._pending:
            self._pending.append(record)
            return
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # no loop: nothing would flush it later
            self._file.write(record)
            return
        self._pending.append(record)
        loop.call_soon(self.flush)

    def flush(self) -> None:
        """Write the records still held (the loop does it after each pass that added some)."""
        if self._pending and self._file is not None:
            self._file.write(b"".join(self._pending))
        self._pending.clear()

    def close(self) -> None:
        if self._file is not None:
            self.flush()
            self._file.close()
            self._file = None

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_records(data: bytes) -> list[tuple[float, bytes]]:
    """The (UNIX time s, raw frame) records of a .tlog's bytes, in order; reading stops at the
    first record that holds no MAVLink frame (a torn tail)."""
    from links.stream import FrameSplitter
    from links.transport import LinkStats

    out: list[tuple[float, bytes]] = []
    i = 0
    while i + 8 < len(data):
        (stamp,) = _STAMP.unpack_from(data, i)
        frames = FrameSplitter(LinkStats()).feed(data[i + 8:i + 8 + 280])
        if not frames or not data.startswith(frames[0], i + 8):
            break
        out.append((stamp * 1e-6, frames[0]))
        i += 8 + len(frames[0])
    return out


def frame_ids(frame: bytes) -> tuple[int, int]:
    """(message id, source system) of a raw MAVLink 1 or 2 frame."""
    if frame[0] == 0xFD:
        return int.from_bytes(frame[7:10], "little"), frame[5]
    return frame[5], frame[3]
