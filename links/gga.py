"""The rover's position as an NMEA GGA sentence, for an NTRIP caster (links/ntrip.py).

A virtual-reference-station (VRS) or nearest-base mount point computes its corrections for where
the rover is, so it streams nothing until the client has sent a GGA sentence, and expects a new
one every few seconds. The sentence is built with pynmeagps (a dependency of pyrtcm already), so
its fields and its checksum are NMEA 0183's. The swarm's position is its first vehicle's latest
GLOBAL_POSITION_INT, or the mission origin until one has arrived: one position for the whole
swarm is what a caster serving one base expects (the vehicles fly metres apart).
"""

from __future__ import annotations

import datetime
from typing import Any

from pynmeagps import GET, NMEAMessage

from links.frames import GeoPoint

# GPS_RAW_INT fix_type -> GGA quality: 1 GPS, 2 DGPS, 4 RTK fixed, 5 RTK float (0 stays 0)
QUALITY = {0: 0, 1: 0, 2: 1, 3: 1, 4: 2, 5: 5, 6: 4, 7: 1, 8: 1}


def gga(p: GeoPoint, fix_type: int = 3, satellites: int = 10, hdop: float = 1.0,
        when: datetime.datetime | None = None) -> bytes:
    """``$GPGGA,...*CS\\r\\n`` for ``p`` (degrees, metres above mean sea level) at ``when`` (UTC, now
    by default). ``fix_type`` is GPS_RAW_INT's (3: 3D fix -> GGA quality 1)."""
    t = (when or datetime.datetime.now(datetime.timezone.utc)).time()
    msg = NMEAMessage("GP", "GGA", GET, time=t, lat=p.lat, NS="N" if p.lat >= 0 else "S", lon=p.lon,
                      EW="E" if p.lon >= 0 else "W", quality=QUALITY.get(int(fix_type), 1),
                      numSV=max(int(satellites), 4), HDOP=hdop, alt=round(p.alt, 1), altUnit="M", sep=0.0,
                      sepUnit="M", diffAge="", diffStation="")
    return msg.serialize()


def swarm_position(links: list[Any]) -> tuple[GeoPoint, int, int] | None:
    """(position, fix type, satellites) of the swarm for a caster: the first vehicle's latest
    global position, else the swarm's origin; None while neither is known."""
    for lk in links:
        for v in getattr(lk, "vehicles", {}).values():
            s = v.state
            if s.global_position is not None:
                return s.global_position, s.gps_fix or 3, s.satellites or 10
    for lk in links:
        frame = getattr(getattr(lk, "swarm", None), "frame", None)
        if frame is not None:
            return frame.origin, 3, 10
    return None
