"""MAVLink telemetry log (.tlog) writer, in the format MAVProxy and pymavlink's tools read.

A .tlog is a bare sequence of records: an 8-byte big-endian microsecond UNIX timestamp followed
by one raw MAVLink frame. Every record is flushed as it is written, so a crash loses nothing
that was already on the wire.
"""

from __future__ import annotations

import struct
import time
from pathlib import Path
from typing import BinaryIO


class TlogWriter:
    """Append raw MAVLink frames (sent and received) to a .tlog file."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: BinaryIO | None = open(self.path, "ab", buffering=0)  # noqa: SIM115
        self.records = 0

    def write(self, frame: bytes, timestamp: float | None = None) -> None:
        if self._file is None or not frame:
            return
        usec = int((time.time() if timestamp is None else timestamp) * 1e6)
        self._file.write(struct.pack(">Q", usec) + bytes(frame))
        self.records += 1

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
