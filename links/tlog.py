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
