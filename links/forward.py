"""A ground station beside the commander (``swarm fly --forward URL``): what mavlink-router does.

Routing rules (one :class:`Forwarder` per station URL):

1. Every frame a vehicle sends that the commander accepted (CRC, signing, its pinned address;
   links.transport) goes to the station unchanged: the station sees every vehicle, on every link,
   with its own system id. Rejected frames (spoofed, garbage) are never forwarded.
2. A frame from the station that names a target system goes to that vehicle's link only; one
   without a target (HEARTBEAT) or with target 0 goes to every link, once per link address.
   Nothing goes back where it came from, and the commander's own frames are not forwarded.
3. On a link with a stream plan (links/budget.py) the station may not change what the vehicles
   stream: REQUEST_DATA_STREAM and SET_MESSAGE_INTERVAL from it are dropped and counted
   (``blocked``), or one MAVProxy asking for its default rates would overrun the radio.
4. Everything else the station sends (parameters, modes, arming) reaches the vehicle: an operator
   at the station outranks the commander, and a mode the commander did not set is treated as a
   pilot taking the vehicle (docs/flying.md).

The station side is a MavEndpoint like a vehicle link (any connection string: ``udpout://`` to
a QGroundControl at 14550, ``udpin://`` for one that sends first, ``tcpin://``), so its frames
are CRC-checked and counted before they are relayed.
"""

from __future__ import annotations

import logging
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from links.transport import MavEndpoint

log = logging.getLogger(__name__)

_STREAM_REQUESTS = frozenset({mavlink.MAVLINK_MSG_ID_REQUEST_DATA_STREAM})
_COMMANDS = frozenset({mavlink.MAVLINK_MSG_ID_COMMAND_LONG, mavlink.MAVLINK_MSG_ID_COMMAND_INT})


class Forwarder:
    """Relays the vehicles' MAVLink on ``links`` (links.vehicle.MavlinkLink) to one station."""

    def __init__(self, station: MavEndpoint, links: list[Any]) -> None:
        self.station = station
        self.links = list(links)
        self.to_station = self.to_vehicles = self.blocked = 0
        self._heard: dict[tuple[str, int], None] = {}  # where a udpin station spoke from
        self._untaps: list[Any] = []
        for lk in self.links:
            tap = self._tap(lk)
            lk.endpoint.taps.append(tap)
            self._untaps.append((lk.endpoint, tap))
        station.subscribe(None, self._from_station)

    @classmethod
    async def open(cls, url: str, links: list[Any]) -> Forwarder:
        """The station's endpoint opened (LinkError naming the problem) and the relay started."""
        ep = await MavEndpoint.open(url)
        log.info("forwarding every vehicle to %s", ep.address)
        return cls(ep, links)

    def _tap(self, lk: Any) -> Any:
        def tap(data: bytes, incoming: bool) -> None:
            if incoming:
                self._to_station(data)

        return tap

    def _destinations(self) -> list[tuple[str, int]]:
        st = self.station
        dests = set(st.peers.values()) | set(self._heard)
        if st._remote is not None:
            dests.add(st._remote)
        return list(dests)

    def _to_station(self, data: bytes) -> None:
        for d in self._destinations():
            self.station.send_raw(data, d)
            self.to_station += 1

    def _from_station(self, msg: Any, addr: tuple[str, int]) -> None:
        self._heard.setdefault(addr, None)
        mid = msg.get_msgId()
        target = getattr(msg, "target_system", 0)
        data = bytes(msg.get_msgbuf())
        for lk in self.links:
            ep = lk.endpoint
            if target and target not in ep.peers:
                continue
            if getattr(lk, "plan", None) is not None and (
                    mid in _STREAM_REQUESTS
                    or mid in _COMMANDS and msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL):
                self.blocked += 1
                continue
            dests = {ep.peers[target]} if target else set(ep.peers.values())
            for d in dests:
                ep.send_raw(data, d)
                self.to_vehicles += 1

    def close(self) -> None:
        log.info("%s: %d frames forwarded to the station, %d of its frames to the vehicles, %d stream "
                 "requests blocked", self.station.address, self.to_station, self.to_vehicles, self.blocked)
        for ep, tap in self._untaps:
            if tap in ep.taps:
                ep.taps.remove(tap)
        self.station.close()
