"""The MAVLink mission protocol as PX4's mission manager (mavlink_mission.cpp) answers it.

A ground station (QGroundControl, MAVProxy) asks every vehicle it sees for its mission, fence
and rally points as it connects, and may upload or clear them. The stub flies OFFBOARD only, but
it answers the protocol like PX4 so that such a station finishes its handshake instead of
retrying for ever: the plans are stored per vehicle (as PX4's dataman), not flown.

What it copies from PX4:

- MISSION_REQUEST_LIST: MISSION_COUNT with the stored count (0 for a new vehicle) and the
  request's mission_type; then MISSION_REQUEST(_INT) k sends item k. A request for an item the
  list does not have ends the transfer with MISSION_ACK MAV_MISSION_ERROR (PX4 answers that, not
  MAV_MISSION_INVALID_SEQUENCE). A request with no download in progress is ignored, as PX4
  ignores it (buggy OSDs send them);
- int and float mode (PX4's ``_int_mode``): MISSION_REQUEST_INT or MISSION_ITEM_INT from the
  station puts the manager in int mode, MISSION_REQUEST or MISSION_ITEM in float mode. In int
  mode items go down as MISSION_ITEM_INT (1e-7 degrees, the ``_INT`` frames) and an upload is
  requested with MISSION_REQUEST_INT; in float mode as MISSION_ITEM (degrees, MAV_FRAME_GLOBAL /
  GLOBAL_RELATIVE_ALT) and MISSION_REQUEST. A MISSION_ACK MAV_MISSION_UNSUPPORTED during an
  upload switches the mode and asks again. The manager starts in int mode, as PX4's main branch
  has since August 2025 (earlier releases started in float mode). An item's ``current`` flag is
  set on the mission's current item;
- MISSION_COUNT from the station: 0 clears that type and is acknowledged at once; more than the
  type holds (PX4's dataman: 64 fence points, 32 rally points; missions here: 1000) is refused
  with MAV_MISSION_NO_SPACE; otherwise items are requested one by one. An item in a frame PX4
  does not take (or an ``_INT`` frame in a float MISSION_ITEM) is refused with
  MAV_MISSION_UNSUPPORTED_FRAME, a command it does not know with MAV_MISSION_UNSUPPORTED, a fence
  or rally item in a mission with MAV_MISSION_ERROR; the transfer ends there. The last item is
  acknowledged MAV_MISSION_ACCEPTED;
- an upload's request is sent again every 250 ms until its item arrives (PX4's
  MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT), so a station on a lossy link need not resend;
- MISSION_CLEAR_ALL: the type (or MAV_MISSION_TYPE_ALL) cleared, MISSION_ACK accepted;
- a transfer left without a message for 5 s is dropped (PX4's protocol timeout);
- MISSION_CURRENT once a second, whatever the stream plan (PX4 sends it from the mission
  manager, not as a stream, so SET_MESSAGE_INTERVAL cannot stop it): the current item (65535
  when there is none), the mission's item count (65535 for an empty one), and
  MISSION_STATE_NOT_STARTED with a stored mission, MISSION_STATE_UNKNOWN without;
- MISSION_ITEM_REACHED: never, as PX4 outside mission mode (its navigator reports an item
  reached only while it flies the mission, and the stub flies OFFBOARD).

Left out: opaque ids and mission checksums (not in this pymavlink dialect), MISSION_SET_CURRENT,
and PX4's per-command reformatting of param1-4 on download (the stub echoes what was uploaded).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

log = logging.getLogger(__name__)
M = mavlink

MISSION, FENCE, RALLY, ALL = (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY,
                              M.MAV_MISSION_TYPE_ALL)
MAX_COUNT = {MISSION: 1000, FENCE: 64, RALLY: 32}
TIMEOUT = 5.0  # s, PX4's MAVLINK_MISSION_PROTOCOL_TIMEOUT_DEFAULT
RETRY = 0.25  # s, PX4's MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT: an upload's request sent again
CURRENT_PERIOD = 1.0  # s, MISSION_CURRENT (PX4's _slow_rate_limiter)
NO_ITEM = 0xFFFF
FLOAT_FRAMES = {M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_RELATIVE_ALT}
INT_FRAMES = {M.MAV_FRAME_GLOBAL_INT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
RELATIVE = {M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}
FENCE_RALLY = {M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION,
               M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION,
               M.MAV_CMD_NAV_RALLY_POINT}
# the commands PX4's parser takes in a global frame, and in MAV_FRAME_MISSION (no position)
GLOBAL_COMMANDS = FENCE_RALLY | {
    M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_NAV_LAND,
    M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LOITER_TO_ALT, M.MAV_CMD_NAV_ROI, M.MAV_CMD_DO_SET_ROI,
    M.MAV_CMD_DO_SET_ROI_LOCATION, M.MAV_CMD_NAV_VTOL_TAKEOFF, M.MAV_CMD_NAV_VTOL_LAND,
    M.MAV_CMD_CONDITION_GATE, M.MAV_CMD_NAV_FENCE_RETURN_POINT,
}
MISSION_COMMANDS = {
    M.MAV_CMD_DO_JUMP, M.MAV_CMD_NAV_ROI, M.MAV_CMD_DO_SET_ROI, M.MAV_CMD_DO_WINCH, M.MAV_CMD_DO_GRIPPER,
    M.MAV_CMD_DO_CHANGE_SPEED, M.MAV_CMD_DO_SET_HOME, M.MAV_CMD_DO_LAND_START, M.MAV_CMD_DO_TRIGGER_CONTROL,
    M.MAV_CMD_DO_DIGICAM_CONTROL, M.MAV_CMD_DO_MOUNT_CONFIGURE, M.MAV_CMD_DO_MOUNT_CONTROL,
    M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, M.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, M.MAV_CMD_SET_CAMERA_FOCUS,
    M.MAV_CMD_IMAGE_START_CAPTURE, M.MAV_CMD_IMAGE_STOP_CAPTURE, M.MAV_CMD_VIDEO_START_CAPTURE,
    M.MAV_CMD_VIDEO_STOP_CAPTURE, M.MAV_CMD_DO_CONTROL_VIDEO, M.MAV_CMD_DO_SET_CAM_TRIGG_DIST,
    M.MAV_CMD_OBLIQUE_SURVEY, M.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL, M.MAV_CMD_SET_CAMERA_MODE,
    M.MAV_CMD_DO_VTOL_TRANSITION, M.MAV_CMD_NAV_DELAY, M.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    M.MAV_CMD_DO_SET_ROI_WPNEXT_OFFSET, M.MAV_CMD_DO_SET_ROI_NONE, M.MAV_CMD_CONDITION_DELAY,
    M.MAV_CMD_CONDITION_DISTANCE,
}
MESSAGES = {getattr(M, f"MAVLINK_MSG_ID_MISSION_{n}") for n in (
    "REQUEST_LIST", "REQUEST", "REQUEST_INT", "COUNT", "ITEM", "ITEM_INT", "CLEAR_ALL", "ACK")}


@dataclass
class Item:
    """A stored item as PX4's dataman keeps it: a position in degrees (or the MAV_FRAME_MISSION
    params 5 and 6), whatever message and mode it came in."""

    command: int
    frame: int  # MAV_FRAME_GLOBAL, MAV_FRAME_GLOBAL_RELATIVE_ALT or MAV_FRAME_MISSION
    autocontinue: int
    params: tuple[float, float, float, float]
    x: float
    y: float
    z: float


@dataclass
class MissionStore:
    """One vehicle's plans and its one transfer (PX4 runs one at a time)."""

    items: dict[int, list[Item]] = field(default_factory=lambda: {MISSION: [], FENCE: [], RALLY: []})
    state: str = "idle"  # idle, send (a download), get (an upload)
    kind: int = MISSION
    partner: tuple[int, int] = (0, 0)
    seq: int = 0  # the next item to send or to get
    count: int = 0
    incoming: list[Item] = field(default_factory=list)
    last: float = 0.0  # monotonic time of the transfer's last message
    int_mode: bool = True  # PX4's _int_mode: the _INT messages, or the float ones
    current: int = 0  # the mission's current item (-1: none marked)
    incoming_current: int = -1
    sent: float = 0.0  # monotonic time of the last request of an upload (retried after RETRY)
    reply: Callable[[Any], None] | None = None  # to the transfer's partner


def parse(m: Any, kind: int, int_mode: bool) -> tuple[int, Item | None]:
    """MAV_MISSION_ACCEPTED and the item as stored, or the error PX4's parser gives it
    (parse_mavlink_mission_item: an _INT frame is a global one only in int mode)."""
    if m.frame in FLOAT_FRAMES or int_mode and m.frame in INT_FRAMES:
        ok = m.command in GLOBAL_COMMANDS
        frame = M.MAV_FRAME_GLOBAL_RELATIVE_ALT if m.frame in RELATIVE else M.MAV_FRAME_GLOBAL
        scale = 1e-7 if int_mode else 1.0
    elif m.frame == M.MAV_FRAME_MISSION:
        ok, frame, scale = m.command in MISSION_COMMANDS, M.MAV_FRAME_MISSION, 1.0
    else:
        return M.MAV_MISSION_UNSUPPORTED_FRAME, None
    if not ok:
        return M.MAV_MISSION_UNSUPPORTED, None
    if kind == MISSION and m.command in FENCE_RALLY:
        return M.MAV_MISSION_ERROR, None
    params = (m.param1, m.param2, m.param3, m.param4)
    item = Item(m.command, frame, m.autocontinue, params, m.x * scale, m.y * scale, m.z)
    return M.MAV_MISSION_ACCEPTED, item


def _int32(v: float) -> int:
    """An int32 field from a float a station sent: rounded, clamped; NaN as 0 (a fuzzed item
    must not stop the stub: PX4's C cast of such a value is undefined)."""
    if not math.isfinite(v):
        return 0
    return int(max(-2**31, min(2**31 - 1, round(v))))


def as_message(item: Item, seq: int, kind: int, target: tuple[int, int], int_mode: bool,
               current: bool) -> Any:
    """A stored item as the download sends it: MISSION_ITEM_INT in int mode (1e-7 degrees, the
    _INT frames), MISSION_ITEM in float mode (format_mavlink_mission_item)."""
    frame, x, y = item.frame, item.x, item.y
    if int_mode:
        if frame != M.MAV_FRAME_MISSION:
            frame = {M.MAV_FRAME_GLOBAL: M.MAV_FRAME_GLOBAL_INT,
                     M.MAV_FRAME_GLOBAL_RELATIVE_ALT: M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT}[frame]
            x, y = x * 1e7, y * 1e7
        return M.MAVLink_mission_item_int_message(
            target[0], target[1], seq, frame, item.command, int(current), item.autocontinue, *item.params,
            _int32(x), _int32(y), item.z, kind)
    return M.MAVLink_mission_item_message(target[0], target[1], seq, frame, item.command, int(current),
                                          item.autocontinue, *item.params, x, y, item.z, kind)


class MissionServer:
    """Answers one vehicle's mission messages; ``send(msg)`` replies to the sender."""

    def __init__(self, sysid: int) -> None:
        self.sysid = sysid
        self.store = MissionStore()
        self._next_current = 0.0  # sim time of the next MISSION_CURRENT

    def _for_me(self, m: Any) -> bool:
        return m.target_system == self.sysid and m.target_component in (0, 1, M.MAV_COMP_ID_MISSIONPLANNER)

    def handle(self, m: Any, send: Callable[[Any], None]) -> None:
        if not self._for_me(m):
            return
        st, now = self.store, time.monotonic()
        if st.state != "idle" and now - st.last > TIMEOUT:
            log.info("vehicle %d: mission transfer timed out", self.sysid)
            st.state = "idle"
        src = (m.get_srcSystem(), m.get_srcComponent())
        kind = getattr(m, "mission_type", MISSION)
        mid = m.get_msgId()
        if mid in (M.MAVLINK_MSG_ID_MISSION_REQUEST, M.MAVLINK_MSG_ID_MISSION_ITEM):
            st.int_mode = False  # PX4: "the request comes in the old float mode, so we switch to it"
        elif mid in (M.MAVLINK_MSG_ID_MISSION_REQUEST_INT, M.MAVLINK_MSG_ID_MISSION_ITEM_INT):
            st.int_mode = True

        def ack(code: int, to: tuple[int, int] = src, of: int = kind) -> None:
            send(M.MAVLink_mission_ack_message(to[0], to[1], code, of))

        if mid == M.MAVLINK_MSG_ID_MISSION_REQUEST_LIST:
            if st.state == "send" and st.seq == st.count:
                st.state = "idle"  # every item went: a new list may start without the ack
            if st.state != "idle" and not (st.state == "send" and st.partner == src and st.kind == kind):
                return  # PX4: "download request ignored, already active"
            if kind not in MAX_COUNT:
                ack(M.MAV_MISSION_UNSUPPORTED)
                return
            st.state, st.kind, st.partner, st.seq, st.last = "send", kind, src, 0, now
            st.count = len(st.items[kind])
            send(M.MAVLink_mission_count_message(src[0], src[1], st.count, kind))
        elif mid in (M.MAVLINK_MSG_ID_MISSION_REQUEST, M.MAVLINK_MSG_ID_MISSION_REQUEST_INT):
            if st.state != "send" or src != st.partner or kind != st.kind:
                return  # no download in progress (or another's): ignored, as PX4 does
            st.last = now
            if m.seq == st.seq and st.seq < st.count:
                st.seq += 1
            elif m.seq != st.seq - 1 or m.seq >= st.count:
                st.state = "idle"
                ack(M.MAV_MISSION_ERROR, st.partner, st.kind)
                return
            send(as_message(st.items[kind][m.seq], m.seq, kind, src, st.int_mode,
                            kind == MISSION and m.seq == st.current))
        elif mid == M.MAVLINK_MSG_ID_MISSION_ACK:
            if src != st.partner:
                return
            if st.state == "send" and kind == st.kind:
                st.state = "idle"
            elif st.state == "get":
                if m.type == M.MAV_MISSION_UNSUPPORTED:  # the station takes the other mode: ask again
                    st.int_mode = not st.int_mode
                    self._request(send)
                elif m.type == M.MAV_MISSION_OPERATION_CANCELLED:
                    st.state = "idle"
        elif mid == M.MAVLINK_MSG_ID_MISSION_COUNT:
            self._count(m, src, kind, now, send, ack)
        elif mid in (M.MAVLINK_MSG_ID_MISSION_ITEM, M.MAVLINK_MSG_ID_MISSION_ITEM_INT):
            self._item(m, src, kind, now, send, ack)
        elif mid == M.MAVLINK_MSG_ID_MISSION_CLEAR_ALL:
            if st.state != "idle":
                return  # PX4: "IGN CLEAR CMD: Busy"
            if kind not in (*MAX_COUNT, ALL):
                ack(M.MAV_MISSION_ERROR)
                return
            for k in MAX_COUNT if kind == ALL else (kind,):
                st.items[k] = []
            if kind in (MISSION, ALL):
                st.current = 0
            ack(M.MAV_MISSION_ACCEPTED)

    def _request(self, send: Callable[[Any], None]) -> None:
        """Ask the upload's partner for item ``seq``, in the manager's mode."""
        st = self.store
        make = M.MAVLink_mission_request_int_message if st.int_mode else M.MAVLink_mission_request_message
        send(make(st.partner[0], st.partner[1], st.seq, st.kind))
        st.sent, st.reply = time.monotonic(), send

    def poll(self, sim_time: float, broadcast: Callable[[Any], None]) -> None:
        """What PX4's mission manager sends unasked (its send(), run every loop): an upload's
        request again after RETRY, a transfer dropped after TIMEOUT, MISSION_CURRENT at 1 Hz."""
        st, now = self.store, time.monotonic()
        if st.state != "idle" and now - st.last > TIMEOUT:
            log.info("vehicle %d: mission transfer timed out", self.sysid)
            st.state = "idle"
        elif st.state == "get" and now - st.sent > RETRY and st.reply is not None:
            self._request(st.reply)
        if sim_time >= self._next_current:
            self._next_current = max(self._next_current + CURRENT_PERIOD, sim_time)
            broadcast(self.mission_current())

    def mission_current(self) -> Any:
        """MISSION_CURRENT as PX4's send_mission_current fills it."""
        n, cur = len(self.store.items[MISSION]), self.store.current
        state = M.MISSION_STATE_NOT_STARTED if n else M.MISSION_STATE_UNKNOWN
        seq = cur & NO_ITEM if cur >= 0 else NO_ITEM
        return M.MAVLink_mission_current_message(seq, n or NO_ITEM, state, 0)

    def _count(self, m: Any, src: tuple[int, int], kind: int, now: float, send: Callable[[Any], None],
               ack: Callable[..., None]) -> None:
        st = self.store
        if st.state == "get" and src == st.partner and st.seq == 0:
            st.last = now  # our first request was lost: ask again
        elif st.state != "idle":
            ack(M.MAV_MISSION_ERROR)  # busy
            return
        elif kind not in MAX_COUNT:
            ack(M.MAV_MISSION_INVALID)
            return
        elif m.count > MAX_COUNT[kind]:
            ack(M.MAV_MISSION_NO_SPACE)
            return
        elif m.count == 0:
            st.items[kind] = []
            if kind == MISSION:
                st.current = 0
            ack(M.MAV_MISSION_ACCEPTED)
            return
        else:
            st.state, st.kind, st.partner, st.seq, st.count, st.last = "get", kind, src, 0, m.count, now
            st.incoming, st.incoming_current = [], -1
        self._request(send)

    def _item(self, m: Any, src: tuple[int, int], kind: int, now: float, send: Callable[[Any], None],
              ack: Callable[..., None]) -> None:
        st = self.store
        if src != st.partner:
            return  # PX4: "REJ. MIS ITEM: partner id mismatch"
        if kind != st.kind:
            ack(M.MAV_MISSION_ERROR, of=st.kind)
            return
        if st.state == "idle":
            # a repeat of the last item: the station missed our ack
            ack(M.MAV_MISSION_ACCEPTED if st.seq == m.seq + 1 else M.MAV_MISSION_ERROR)
            return
        if st.state != "get":
            ack(M.MAV_MISSION_ERROR)
            return
        st.last = now
        if m.seq != st.seq:
            return  # not the expected item: ignored
        code, item = parse(m, kind, st.int_mode)
        if item is None:
            st.state = "idle"
            ack(code)
            return
        st.incoming.append(item)
        if m.current:
            st.incoming_current = m.seq
        st.seq += 1
        if st.seq == st.count:
            st.items[kind] = st.incoming
            if kind == MISSION:
                st.current = st.incoming_current
            st.state = "idle"
            log.info("vehicle %d: %d items of mission type %d stored", self.sysid, st.count, kind)
            ack(M.MAV_MISSION_ACCEPTED)
        else:
            self._request(send)
