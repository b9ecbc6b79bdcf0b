"""The stub answers a ground station's mission protocol as PX4's mission manager does (real UDP
on 127.0.0.1, a pymavlink station), and reports the geofence in SYS_STATUS as PX4 does."""

from __future__ import annotations

import asyncio
import time

from pymavlink.dialects.v20 import common as mavlink
from test_stub_support import close_stub, open_stub

M = mavlink
TYPES = (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY)


def _item(seq: int, kind: int = M.MAV_MISSION_TYPE_MISSION, frame: int = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
          command: int = M.MAV_CMD_NAV_WAYPOINT) -> object:
    return M.MAVLink_mission_item_int_message(1, 1, seq, frame, command, 0, 1, 0, 0, 0, 0,
                                              473977418 + seq, 85455939, 10.0 + seq, kind)


async def _ack(g, since: float) -> object:
    return await g.wait_for("MISSION_ACK", timeout=2, since=since)


async def test_download_of_an_empty_vehicle_each_type():
    stub, (g,) = await open_stub()
    try:
        for kind in TYPES:
            t = time.monotonic()
            g.send(M.MAVLink_mission_request_list_message(1, 1, kind))
            count = await g.wait_for("MISSION_COUNT", timeout=2, since=t)
            assert (count.count, count.mission_type, count.target_system) == (0, kind, 255)
            g.send(M.MAVLink_mission_ack_message(1, 1, M.MAV_MISSION_ACCEPTED, kind))
        # a request with no download in progress: ignored, as PX4 does
        t = time.monotonic()
        g.send(M.MAVLink_mission_request_int_message(1, 1, 0, 0))
        await asyncio.sleep(0.3)
        assert g.of_type("MISSION_ACK", t) == [] and g.of_type("MISSION_ITEM_INT", t) == []
        # an item past the end during a download: the transfer ends in MAV_MISSION_ERROR
        g.send(M.MAVLink_mission_request_list_message(1, 1, 0))
        await g.wait_for("MISSION_COUNT", timeout=2, since=t)
        t = time.monotonic()
        g.send(M.MAVLink_mission_request_int_message(1, 1, 0, 0))
        ack = await _ack(g, t)
        assert (ack.type, ack.mission_type) == (M.MAV_MISSION_ERROR, 0)
        for kind in (*TYPES, M.MAV_MISSION_TYPE_ALL):
            t = time.monotonic()
            g.send(M.MAVLink_mission_clear_all_message(1, 1, kind))
            ack = await _ack(g, t)
            assert (ack.type, ack.mission_type) == (M.MAV_MISSION_ACCEPTED, kind)
        # another vehicle's messages are not answered
        t = time.monotonic()
        g.send(M.MAVLink_mission_request_list_message(2, 1, 0))
        await asyncio.sleep(0.3)
        assert g.of_type("MISSION_COUNT", t) == []
    finally:
        await close_stub(stub, [g])


async def test_upload_item_by_item_then_download():
    stub, (g,) = await open_stub()
    try:
        t = time.monotonic()
        g.send(M.MAVLink_mission_count_message(1, 1, 3, 0))
        for seq in range(3):
            req = await g.wait_for("MISSION_REQUEST_INT", lambda m, s=seq: m.seq == s, timeout=2, since=t)
            assert req.mission_type == 0 and req.target_system == 255
            g.send(_item(seq))
        ack = await _ack(g, t)
        assert ack.type == M.MAV_MISSION_ACCEPTED
        t = time.monotonic()
        g.send(M.MAVLink_mission_request_list_message(1, 1, 0))
        assert (await g.wait_for("MISSION_COUNT", timeout=2, since=t)).count == 3
        for seq in range(3):
            g.send(M.MAVLink_mission_request_int_message(1, 1, seq, 0))
            it = await g.wait_for("MISSION_ITEM_INT", lambda m, s=seq: m.seq == s, timeout=2, since=t)
            assert (it.x, it.z, it.command, it.frame) == (473977418 + seq, 10.0 + seq, M.MAV_CMD_NAV_WAYPOINT,
                                                          M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
        g.send(M.MAVLink_mission_ack_message(1, 1, M.MAV_MISSION_ACCEPTED, 0))
        # MISSION_COUNT 0 clears, acknowledged at once
        t = time.monotonic()
        g.send(M.MAVLink_mission_count_message(1, 1, 0, 0))
        assert (await _ack(g, t)).type == M.MAV_MISSION_ACCEPTED
        g.send(M.MAVLink_mission_request_list_message(1, 1, 0))
        assert (await g.wait_for("MISSION_COUNT", timeout=2, since=t)).count == 0
    finally:
        await close_stub(stub, [g])


async def test_upload_refusals_name_the_error():
    stub, (g,) = await open_stub()
    try:
        async def refused(count: object, item: object | None = None) -> int:
            t = time.monotonic()
            g.send(count)
            if item is not None:
                await g.wait_for("MISSION_REQUEST_INT", timeout=2, since=t)
                g.send(item)
            return (await _ack(g, t)).type

        fence = M.MAV_MISSION_TYPE_FENCE
        assert await refused(M.MAVLink_mission_count_message(1, 1, 65, fence)) == M.MAV_MISSION_NO_SPACE
        assert await refused(M.MAVLink_mission_count_message(1, 1, 2, 0),
                             _item(0, frame=M.MAV_FRAME_LOCAL_NED)) == M.MAV_MISSION_UNSUPPORTED_FRAME
        assert await refused(M.MAVLink_mission_count_message(1, 1, 2, 0),
                             _item(0, command=31999)) == M.MAV_MISSION_UNSUPPORTED
        assert await refused(M.MAVLink_mission_count_message(1, 1, 1, 0),
                             _item(0, command=M.MAV_CMD_NAV_RALLY_POINT)) == M.MAV_MISSION_ERROR
        # none of the refused uploads was stored
        t = time.monotonic()
        g.send(M.MAVLink_mission_request_list_message(1, 1, 0))
        assert (await g.wait_for("MISSION_COUNT", timeout=2, since=t)).count == 0
    finally:
        await close_stub(stub, [g])


async def test_sys_status_geofence_bits_as_px4():
    # PX4 (streams/SYS_STATUS.hpp) maps no health component to MAV_SYS_STATUS_GEOFENCE: the bit is
    # clear in present, enabled and health alike, and no FENCE_STATUS is streamed
    stub, (g,) = await open_stub()
    try:
        st = await g.wait_for("SYS_STATUS", timeout=3, since=0.0)
        bit = M.MAV_SYS_STATUS_GEOFENCE
        assert (st.onboard_control_sensors_present & bit, st.onboard_control_sensors_enabled & bit,
                st.onboard_control_sensors_health & bit) == (0, 0, 0)
        await asyncio.sleep(1.0)
        assert g.of_type("FENCE_STATUS") == []
    finally:
        await close_stub(stub, [g])


def _float_item(seq: int, frame: int = M.MAV_FRAME_GLOBAL_RELATIVE_ALT, current: int = 0) -> object:
    return M.MAVLink_mission_item_message(1, 1, seq, frame, M.MAV_CMD_NAV_WAYPOINT, current, 1, 0, 0, 0, 0,
                                          47.3977418 + seq * 1e-5, 8.5455939, 10.0 + seq, 0)


async def test_an_unanswered_upload_request_is_sent_again_every_250_ms():
    # PX4's mission manager asks again for the item it waits for (MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT)
    stub, (g,) = await open_stub()
    try:
        t = time.monotonic()
        g.send(M.MAVLink_mission_count_message(1, 1, 2, 0))
        await asyncio.sleep(1.0)  # the station stays silent
        stamps = [s for s, m in g.msgs if s >= t and m.get_type() == "MISSION_REQUEST_INT" and m.seq == 0]
        assert 3 <= len(stamps) <= 5, stamps  # the first, then one every 250 ms
        gaps = [b - a for a, b in zip(stamps, stamps[1:])]
        assert all(0.2 <= d <= 0.4 for d in gaps), gaps
        t = time.monotonic()
        g.send(_item(0))
        await g.wait_for("MISSION_REQUEST_INT", lambda m: m.seq == 1, timeout=1, since=t)
        g.send(_item(1))
        assert (await _ack(g, t)).type == M.MAV_MISSION_ACCEPTED
        t = time.monotonic()
        await asyncio.sleep(0.6)  # the upload is over: no more requests
        assert g.of_type("MISSION_REQUEST_INT", t) == [] and g.of_type("MISSION_REQUEST", t) == []
    finally:
        await close_stub(stub, [g])


async def test_float_mission_items_up_and_down():
    # MISSION_ITEM puts PX4's manager in float mode: its next request is MISSION_REQUEST, and a
    # MISSION_REQUEST download gets MISSION_ITEM in degrees; MISSION_REQUEST_INT gets the _INT form
    stub, (g,) = await open_stub()
    try:
        t = time.monotonic()
        g.send(M.MAVLink_mission_count_message(1, 1, 3, 0))
        await g.wait_for("MISSION_REQUEST_INT", lambda m: m.seq == 0, timeout=2, since=t)
        g.send(_float_item(0, current=1))
        for seq in (1, 2):
            await g.wait_for("MISSION_REQUEST", lambda m, s=seq: m.seq == s, timeout=2, since=t)
            g.send(_float_item(seq))
        assert (await _ack(g, t)).type == M.MAV_MISSION_ACCEPTED
        t = time.monotonic()
        g.send(M.MAVLink_mission_request_list_message(1, 1, 0))
        assert (await g.wait_for("MISSION_COUNT", timeout=2, since=t)).count == 3
        for seq in range(3):
            g.send(M.MAVLink_mission_request_message(1, 1, seq, 0))
            it = await g.wait_for("MISSION_ITEM", lambda m, s=seq: m.seq == s, timeout=2, since=t)
            assert it.frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT and it.current == (seq == 0)
            assert abs(it.x - (47.3977418 + seq * 1e-5)) < 1e-5 and it.z == 10.0 + seq
        g.send(M.MAVLink_mission_ack_message(1, 1, M.MAV_MISSION_ACCEPTED, 0))
        assert g.of_type("MISSION_ITEM_INT", t) == []
        t = time.monotonic()
        g.send(M.MAVLink_mission_request_list_message(1, 1, 0))
        await g.wait_for("MISSION_COUNT", timeout=2, since=t)
        for seq in range(2):
            g.send(M.MAVLink_mission_request_int_message(1, 1, seq, 0))
            it = await g.wait_for("MISSION_ITEM_INT", lambda m, s=seq: m.seq == s, timeout=2, since=t)
        assert it.frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT  # (a float32's 4e-6 degrees went up)
        assert abs(it.x - 473977518) < 40 and abs(it.y - 85455939) < 40
        g.send(M.MAVLink_mission_ack_message(1, 1, M.MAV_MISSION_OPERATION_CANCELLED, 0))
        # an _INT frame in a float MISSION_ITEM is not a frame PX4's float parser takes
        t = time.monotonic()
        g.send(M.MAVLink_mission_count_message(1, 1, 1, 0))
        await g.wait_for("MISSION_REQUEST_INT", timeout=2, since=t)
        g.send(_float_item(0, frame=M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT))
        assert (await _ack(g, t)).type == M.MAV_MISSION_UNSUPPORTED_FRAME
    finally:
        await close_stub(stub, [g])


async def test_a_station_that_refuses_the_int_request_is_asked_in_float():
    stub, (g,) = await open_stub()
    try:
        t = time.monotonic()
        g.send(M.MAVLink_mission_count_message(1, 1, 1, 0))
        await g.wait_for("MISSION_REQUEST_INT", timeout=2, since=t)
        t = time.monotonic()
        g.send(M.MAVLink_mission_ack_message(1, 1, M.MAV_MISSION_UNSUPPORTED, 0))
        req = await g.wait_for("MISSION_REQUEST", timeout=1, since=t)
        assert req.seq == 0
        g.send(_float_item(0))
        assert (await _ack(g, t)).type == M.MAV_MISSION_ACCEPTED
    finally:
        await close_stub(stub, [g])


async def test_mission_current_once_a_second_and_no_item_reached():
    stub, (g,) = await open_stub()
    try:
        t = time.monotonic()
        await asyncio.sleep(2.2)
        cur = g.of_type("MISSION_CURRENT", t)
        assert 2 <= len(cur) <= 3, len(cur)
        assert (cur[-1].seq, cur[-1].total, cur[-1].mission_state) == (0, 65535, M.MISSION_STATE_UNKNOWN)
        # not a stream: SET_MESSAGE_INTERVAL cannot stop it (PX4 has no stream of that name)
        ack = await g.command(1, M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_MISSION_CURRENT, -1)
        assert ack.result != M.MAV_RESULT_ACCEPTED
        t = time.monotonic()
        g.send(M.MAVLink_mission_count_message(1, 1, 2, 0))
        for seq in range(2):
            await g.wait_for("MISSION_REQUEST_INT", lambda m, s=seq: m.seq == s, timeout=2, since=t)
            g.send(_item(seq))
        await _ack(g, t)
        cur = await g.wait_for("MISSION_CURRENT", lambda m: m.total == 2, timeout=2, since=t)
        assert (cur.seq, cur.mission_state) == (65535, M.MISSION_STATE_NOT_STARTED)  # no item marked current
        assert g.of_type("MISSION_ITEM_REACHED") == []  # the stub never flies the mission
    finally:
        await close_stub(stub, [g])


def test_a_non_finite_float_item_goes_down_as_int_without_raising():
    # a station's float item may hold NaN or a huge latitude: the int download must not raise
    from sim_stub.mission_proto import MissionServer

    station, out = M.MAVLink(None, 255, 190), []
    server = MissionServer(1)

    def feed(msg: object) -> None:
        server.handle(M.MAVLink(None).parse_char(msg.pack(station)), out.append)

    feed(M.MAVLink_mission_count_message(1, 1, 1, 0))
    feed(M.MAVLink_mission_item_message(1, 1, 0, M.MAV_FRAME_GLOBAL, M.MAV_CMD_NAV_WAYPOINT, 0, 1, 0, 0, 0, 0,
                                        float("nan"), 1e30, 5.0, 0))
    feed(M.MAVLink_mission_request_list_message(1, 1, 0))
    feed(M.MAVLink_mission_request_int_message(1, 1, 0, 0))
    item = out[-1]
    assert item.get_type() == "MISSION_ITEM_INT" and (item.x, item.y) == (0, 2**31 - 1)
    item.pack(M.MAVLink(None, 1, 1))  # (fits its int32 fields)
