"""links/: frame math, codec robustness, commands, streamer and signing against a pymavlink peer.

The peer here is a deliberately small PX4 imitation on real UDP (127.0.0.1, ephemeral ports) that
we control completely: it is how signing is tested on both sides (the stub may not sign) and how
ACK results are forced. The end-to-end flights against the real stub are in test_links_stub.py.
"""

from __future__ import annotations

import asyncio
import math
import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

import links
from commander import dq
from links import frames
from links.commands import CommandDenied, CommandRejected, CommandTimeout
from links.signing import decode_key, enable_signing, load_key, sign_with
from links.state import decode_px4_mode, encode_px4_mode
from links.transport import LinkError, MavEndpoint, parse_address

HOME = (47.397742, 8.545594, 488.0)


# ------------------------------------------------------------------------------ peer
class FakePx4(asyncio.DatagramProtocol):
    """A tiny PX4-like vehicle: telemetry at fixed rates, scripted COMMAND_ACK results."""

    def __init__(
        self,
        sysid: int,
        gcs_port: int,  # 0: a free one, chosen once this vehicle's socket is bound
        local_ned=(0.0, 0.0, 0.0),
        origin=HOME,
        key: bytes | None = None,
        sign: bool = True,
    ) -> None:
        self.sysid = sysid
        self.gcs = ("127.0.0.1", gcs_port)
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.mav.robust_parsing = True
        if key is not None:
            sign_with(self.mav, key, link_id=1, sign_outgoing=sign)
        self.p = np.array(local_ned, dtype=float)
        self.origin = origin
        self.results: dict[int, list[int]] = {}  # command -> results to answer, in order (last repeats)
        self.silent = False
        self.commands: list = []
        self.setpoints: list[tuple[float, object]] = []
        self.heartbeats_from_gcs = 0
        self.rejected_signature = 0
        self.transport = None
        self._task = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def send(self, msg) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.transport.sendto(bytes(buf), self.gcs)

    def datagram_received(self, data, addr) -> None:
        for m in self.mav.parse_buffer(data) or []:
            t = m.get_type()
            if t == "BAD_DATA":
                self.rejected_signature += "signature" in str(m.reason)
                continue
            if self.silent:
                continue
            if t == "HEARTBEAT":
                self.heartbeats_from_gcs += 1
            elif t == "COMMAND_LONG" and m.target_system == self.sysid:
                self.commands.append(m)
                seq = self.results.get(m.command, [0])
                res = seq.pop(0) if len(seq) > 1 else seq[0]
                if res >= 0:
                    self.send(mavlink.MAVLink_command_ack_message(m.command, res, 0, 0, 255, 190))
            elif t in ("SET_POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET"):
                self.setpoints.append((time.monotonic(), m))

    async def start(self) -> FakePx4:
        loop = asyncio.get_running_loop()
        await loop.create_datagram_endpoint(lambda: self, local_addr=("127.0.0.1", 0))
        if self.gcs[1] == 0:  # chosen now, while this socket holds its own port: never the same
            self.gcs = ("127.0.0.1", free_udp_port())
        self._task = loop.create_task(self._stream())
        return self

    async def _stream(self) -> None:
        lat, lon, alt = self.origin
        k = 0
        while True:
            if not self.silent:
                self.send(mavlink.MAVLink_heartbeat_message(2, 12, 1, 3 << 16, 3, 3))
                self.send(mavlink.MAVLink_local_position_ned_message(k, *self.p, 0.0, 0.0, 0.0))
                self.send(mavlink.MAVLink_attitude_quaternion_message(k, 1.0, 0.0, 0.0, 0.0, 0, 0, 0))
                if k % 5 == 0:
                    self.send(
                        mavlink.MAVLink_home_position_message(
                            int(lat * 1e7), int(lon * 1e7), int(alt * 1000), 0, 0, 0, [1, 0, 0, 0], 0, 0, 0
                        )
                    )
                    self.send(
                        mavlink.MAVLink_sys_status_message(
                            0x1000002F, 0x1000002F, 0x1000002F, 0, 12000, 0, 80, 0, 0, 0, 0, 0, 0
                        )
                    )
            k += 1
            await asyncio.sleep(0.02)

    def close(self) -> None:
        if self._task:
            self._task.cancel()
        if self.transport:
            self.transport.close()


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def fake_vehicle(**kw):
    peer = await FakePx4(kw.pop("sysid", 1), 0, **kw).start()
    return peer.gcs[1], peer


# ------------------------------------------------------------------------------ pure functions
def test_parse_address_and_errors():
    assert parse_address("udpin://0.0.0.0:14540") == links.transport.Address("udpin", "0.0.0.0", 14540)
    assert parse_address("udp://:14541").mode == "udpin"
    assert parse_address("udpout://127.0.0.1:14550").host == "127.0.0.1"
    for bad in ("ftp://x:1", "udpin://host", "udpin://h:99999", "14540", "udpout://h:0"):
        with pytest.raises(LinkError, match="connection string"):
            parse_address(bad)


def test_codec_decodes_every_message_as_pymavlink_does():
    # the endpoint's codec decodes unsigned MAVLink 2 frames itself (field offsets precomputed):
    # every message of the dialect, full and with MAVLink 2's trailing zeros trimmed, random
    # payloads, must come out as pymavlink's own decode gives it; a bad CRC is BAD_DATA in both
    # (and the endpoint, which checks the CRC before it decodes, drops it as rx_bad)
    from links.transport import Address, new_codec

    rng = np.random.default_rng(7)
    checked = 0
    for mid, msgtype in sorted(mavlink.mavlink_map.items()):
        size = msgtype.unpacker.size
        for trim in (0, size // 2):
            payload = bytearray(rng.integers(0, 256, size, dtype=np.uint8).tobytes())
            if trim:
                payload[size - trim:] = bytes(trim)
                payload = payload.rstrip(b"\x00") or bytearray(1)
            header = bytearray([0xFD, len(payload), 0, 0, int(rng.integers(256)), int(rng.integers(1, 255)),
                                int(rng.integers(256)), mid & 0xFF, (mid >> 8) & 0xFF, mid >> 16])
            body = header[1:] + payload + bytes([msgtype.crc_extra])
            crc = mavlink.x25crc(body).crc
            frame = bytes(header + payload + bytes([crc & 0xFF, crc >> 8]))
            ref, ours = mavlink.MAVLink(None), new_codec()
            ref.robust_parsing = True
            ep = MavEndpoint(Address("udpin", "127.0.0.1", 0), 255, 190)
            got: list = []
            ep.subscribe(None, lambda m, a, got=got: got.append(m))
            ep._on_datagram(frame, ("127.0.0.1", 9))
            # through the byte-stream parser and as one datagram (the endpoint's way)
            (a,), (b,), (c,) = ref.parse_buffer(frame), ours.parse_buffer(frame), got
            for m in (b, c):
                assert a.get_type() == m.get_type() == msgtype.msgname
                fields = [sorted((k, repr(v)) for k, v in vars(x).items() if k != "_header") for x in (a, m)]
                assert fields[0] == fields[1], msgtype.msgname  # (the raw strings too: "_text_raw")
                assert vars(a.get_header()) == vars(m.get_header())
                assert (a.get_crc(), bytes(a.get_payload()), bytes(a.get_msgbuf()), a.get_signed()) == \
                    (m.get_crc(), bytes(m.get_payload()), bytes(m.get_msgbuf()), m.get_signed())
            assert ours.total_packets_received == 1 and ours.total_bytes_received == len(frame)
            assert ep.mav.total_packets_received == 1 and ep.mav.total_bytes_received == len(frame)
            # and packed again: the same bytes as pymavlink's pack, with the same sequence number
            ref.seq = ours.seq = int(rng.integers(256))
            ref.srcSystem, ref.srcComponent = ours.srcSystem, ours.srcComponent
            assert ours.pack(a) == bytes(a.pack(ref)), msgtype.msgname
            checked += 1
            bad = frame[:-1] + bytes([frame[-1] ^ 0x5A])
            assert ours.parse_buffer(bad)[0].get_type() == ref.parse_buffer(bad)[0].get_type() == "BAD_DATA"
            assert ours.total_receive_errors == 1
            ep._on_datagram(bad, ("127.0.0.1", 9))
            assert ep.stats.rx_bad == 1 and len(got) == 1 and ep.mav.total_receive_errors == 1
    assert checked > 400


def test_a_datagram_that_is_not_one_plain_frame_is_parsed_as_a_byte_stream():
    # the endpoint splits datagrams itself: what it delivers is what pymavlink's byte-stream
    # parser finds, for frames back to back, garbage before a frame, a cut frame, MAVLink 1, and
    # a lone magic byte after a frame, from the vehicle's own (pinned) address
    from links.transport import Address, new_codec

    tx = new_codec(7, 1)
    hb = bytes(tx.pack(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3)))
    ping = bytes(tx.pack(mavlink.MAVLink_ping_message(5, 9, 0, 0)))
    v1 = bytes(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(tx, force_mavlink1=True))
    rng = np.random.default_rng(3)
    junk = [bytes(rng.integers(0, 256, int(rng.integers(1, 300)), dtype=np.uint8)) for _ in range(200)]
    mixes = [rng.permutation([hb, ping, v1, junk[k], hb[:-3]]) for k in range(200)]
    cases = [hb + ping, b"\x00\x13" + hb, hb[:-3], v1, hb + b"\xfd", *junk,
             *(b"".join(bytes(c) for c in m[: int(rng.integers(1, 6))]) for m in mixes)]
    vehicle = ("127.0.0.1", 14580)
    for data in cases:
        ep = MavEndpoint(Address("udpin", "127.0.0.1", 0), 255, 190)
        got: list = []
        ep.subscribe(7, lambda m, a, got=got: got.append(m))
        ep._on_datagram(hb, vehicle)  # (pins system 7 to its address)
        got.clear()
        ep._on_datagram(data, vehicle)
        ref = mavlink.MAVLink(None)
        ref.robust_parsing = True
        want = [m for m in ref.parse_buffer(data) or [] if m.get_type() != "BAD_DATA"
                and not isinstance(m, mavlink.MAVLink_unknown) and m.get_srcSystem() == 7]
        assert [m.get_type() for m in got] == [m.get_type() for m in want], data
        assert [bytes(m.get_msgbuf()) for m in got] == [bytes(m.get_msgbuf()) for m in want]


def test_ned_enu_and_attitude_conventions():
    np.testing.assert_allclose(frames.ned_to_enu([1.0, 2.0, 3.0]), [2.0, 1.0, -3.0])
    np.testing.assert_allclose(frames.enu_to_ned(frames.ned_to_enu([1.0, 2.0, 3.0])), [1.0, 2.0, 3.0])
    # PX4 yaw 0 (nose north) is ENU yaw pi/2; yaw 90 deg NED (east) is ENU 0
    for yaw_ned in (0.0, 0.3, math.pi / 2, -2.0, 3.0):
        q_ned = frames.euler_ned_to_quat(0.0, 0.0, yaw_ned)
        q_enu = frames.q_ned_frd_to_enu_flu(q_ned)
        got = float(dq.yaw(np.concatenate([q_enu, np.zeros(4)])))
        assert abs(frames.wrap_pi(got - frames.yaw_ned_to_enu(yaw_ned))) < 1e-12
        back = frames.q_enu_flu_to_ned_frd(q_enu)
        assert abs(abs(np.dot(back, q_ned)) - 1.0) < 1e-12
    # positive PX4 roll = right wing down, so the FLU left axis (+y) points up
    q = frames.q_ned_frd_to_enu_flu(frames.euler_ned_to_quat(0.2, 0.0, 0.0))
    from scipy.spatial.transform import Rotation

    left = Rotation.from_quat([q[1], q[2], q[3], q[0]]).apply([0, 1, 0])
    assert left[2] > 0.1


def test_attitude_maps_are_the_rotation_matrices_composed():
    # the quaternion products (the telemetry path) against R_world R_ENU_NED R(q) R_FRD_FLU, for
    # whole swarms at once, with and without an anchor rotation, and their inverse
    from scipy.spatial.transform import Rotation

    def matrix(q):
        return Rotation.from_quat(np.asarray(q)[..., [1, 2, 3, 0]]).as_matrix()

    rng = np.random.default_rng(4)
    q = rng.normal(size=(40, 4)) * np.array([1.0, 1.0, 1.0, 1.0 + 1e-7])  # PX4's are float32-unit
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    rot = Rotation.random(40, random_state=5).as_matrix()
    quat = np.array([frames.VehicleAnchor(frames.GeoPoint(*HOME), np.zeros(3), r).quat for r in rot])
    for r, qw in ((np.eye(3), None), (rot, quat)):
        out = frames.q_ned_frd_to_enu_flu(q, qw)
        assert np.all(out[:, 0] >= 0) and np.allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-12)
        want = r @ frames.R_ENU_NED @ matrix(q) @ frames.R_FRD_FLU
        assert np.abs(matrix(out) - want).max() < 1e-12
        back = frames.q_enu_flu_to_ned_frd(out, qw)
        assert np.abs(np.abs(np.einsum("ij,ij->i", back, q)) - 1.0).max() < 1e-12
    a = frames.VehicleAnchor(frames.GeoPoint(*HOME), np.array([3.0, -4.0, 1.0]), rot[0])
    v = rng.normal(size=(5, 3))
    np.testing.assert_allclose(a.velocity_to_local(v), frames.enu_to_ned(v @ rot[0]), atol=1e-12)
    np.testing.assert_allclose(a.position_to_local(a.position_to_world(v)), v, atol=1e-12)


def test_anchor_maps_vehicle_frames_into_one_world_frame():
    world = frames.SwarmFrame(frames.GeoPoint(*HOME))
    # a vehicle whose local origin is 30 m east, 40 m north, 1 m up of the world origin
    vo = world.geodetic([30.0, 40.0, 1.0])
    a = world.anchor(frames.GeoPoint.from_int(round(vo.lat * 1e7), round(vo.lon * 1e7), round(vo.alt * 1000)))
    np.testing.assert_allclose(a.offset, [30.0, 40.0, 1.0], atol=0.02)  # 1e-7 deg grid ~1.1 cm
    p = a.position_to_world([2.0, 1.0, -10.0])  # local NED: 2 north, 1 east, 10 up
    np.testing.assert_allclose(p, [31.0, 42.0, 11.0], atol=0.02)
    np.testing.assert_allclose(a.position_to_local(p), [2.0, 1.0, -10.0], atol=1e-9)
    np.testing.assert_allclose(a.velocity_to_local(a.velocity_to_world([1.0, -2.0, 0.5])), [1.0, -2.0, 0.5])
    assert np.allclose(a.rot, np.eye(3), atol=1e-4) and not np.array_equal(a.rot, np.eye(3))


def test_batched_world_states_match_the_per_vehicle_maps():
    # the control tick converts every vehicle's telemetry in one batch (links.state.world_states)
    from links.state import VehicleState, world_states

    world = frames.SwarmFrame(frames.GeoPoint(*HOME))
    rng = np.random.default_rng(5)
    states = []
    for i in range(5):
        st = VehicleState(i + 1)
        st.anchor = world.anchor(world.geodetic(rng.uniform(-500, 500, 3)))  # rot differs per vehicle
        q = rng.normal(size=4)
        st.update_local_position(rng.normal(scale=20, size=3), rng.normal(size=3))
        st.update_attitude(q / np.linalg.norm(q))
        states.append(st)
    states.append(VehicleState(9))  # heard nothing yet
    poses, vel, ages = world_states(states)
    for st, pose, v in zip(states[:5], poses, vel):
        assert np.allclose(dq.canonicalize(pose, st.pose), st.pose, atol=1e-12)
        assert np.allclose(v, st.velocity_enu, atol=1e-12)
    assert np.all(np.isnan(poses[5])) and np.all(np.isnan(vel[5])) and ages[5] == math.inf
    assert np.all((ages[:5] >= 0) & (ages[:5] < 1.0))


def test_px4_mode_codec():
    assert decode_px4_mode(393216) == "OFFBOARD"
    assert decode_px4_mode(196608) == "POSCTL"
    assert decode_px4_mode((4 << 16) | (3 << 24)) == "AUTO.LOITER"
    assert encode_px4_mode("auto.land") == (4, 6)
    assert encode_px4_mode("HOLD") == (4, 3)
    with pytest.raises(ValueError, match="unknown PX4 mode"):
        encode_px4_mode("SPORT")


def test_signing_key_forms(tmp_path, monkeypatch):
    raw = bytes(range(32))
    (tmp_path / "k.bin").write_bytes(raw)
    (tmp_path / "k.hex").write_text(raw.hex() + "\n")
    assert load_key(tmp_path / "k.bin") == raw
    assert load_key(tmp_path / "k.hex") == raw
    monkeypatch.setenv("MAVLINK_SIGNING_KEY", "correct horse")
    assert load_key() == decode_key("correct horse") and len(load_key()) == 32
    monkeypatch.delenv("MAVLINK_SIGNING_KEY")
    assert load_key() is None
    with pytest.raises(links.signing.SigningError, match="nope"):
        load_key(tmp_path / "nope")


# ------------------------------------------------------------------------------ endpoint robustness
async def test_garbage_truncated_badcrc_unknown_are_counted_and_survived():
    ep = await MavEndpoint.open("udpin://127.0.0.1:0")
    got = []
    ep.subscribe(None, lambda m, a: got.append(m.get_type()))
    port = ep.local_address[1]
    tx = mavlink.MAVLink(None, srcSystem=7, srcComponent=1)
    good = bytes(mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(tx))
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    # PX4 v1.16's development-dialect ids that common does not know: valid framing, unknown id
    dev_ids = (8, 380, 410, 411, 436)
    unknown = []
    for mid in dev_ids:
        u = bytearray(good)
        u[7:10] = mid.to_bytes(3, "little")
        unknown.append(bytes(u))
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for d in (b"\x00\x01garbage\xff" * 5, good[:7], bytes(bad_crc), *unknown, good, b"\xfd", good):
        s.sendto(d, ("127.0.0.1", port))
    s.sendto(bytes(np.random.default_rng(1).integers(0, 256, 2000, dtype=np.uint8)), ("127.0.0.1", port))
    s.sendto(good, ("127.0.0.1", port))
    await asyncio.sleep(0.2)
    st = ep.stats
    assert got.count("HEARTBEAT") == 3
    assert (
        st.rx_bad >= 2
        and st.rx_truncated >= 2
        and st.rx_unknown == 5
        and st.unknown_ids == dict.fromkeys(dev_ids, 1)
    )
    assert st.rx_messages == 3
    ep.close()
    s.close()


# ------------------------------------------------------------------------------ vehicle against the peer
async def test_commands_ack_denied_rejected_and_timeout():
    port, peer = await fake_vehicle(sysid=3)
    v = await links.connect(f"udpin://127.0.0.1:{port}", timeout=5)
    try:
        assert v.sysid == 3 and v.telemetry.anchored
        await v.action.arm()
        peer.results[400] = [2]
        with pytest.raises(CommandDenied, match=r"vehicle 3: MAV_CMD_COMPONENT_ARM_DISARM \(400\) denied"):
            await v.action.arm()
        peer.results[176] = [1]
        with pytest.raises(CommandRejected, match="vehicle 3: MAV_CMD_DO_SET_MODE.*temporarily rejected"):
            await v.action.set_mode("OFFBOARD")
        peer.results[21] = [-1, -1, 0]  # drop two, then ACK: retries recover
        await v.action.land()
        assert [c.confirmation for c in peer.commands if c.command == 21] == [0, 1, 2]
        peer.results[20] = [-1]  # never answers
        t0 = time.monotonic()
        with pytest.raises(
            CommandTimeout, match=r"vehicle 3: MAV_CMD_NAV_RETURN_TO_LAUNCH \(20\) timed out.* 4 tries"
        ):
            await v.action.rtl()
        assert 1.9 < time.monotonic() - t0 < 2.6
        assert len([c for c in peer.commands if c.command == 20]) == 4
        assert peer.heartbeats_from_gcs >= 1
    finally:
        await v.close()
        peer.close()


def test_bad_setpoints_are_refused_naming_the_vehicle():
    from links.streamer import velocity_setpoint

    sp = velocity_setpoint(np.array([1.0, -2.0, 0.5]), np.float64(0.25), 0.4, 10.0, 3)
    assert sp.v_enu == (1.0, -2.0, 0.5) and type(sp.v_enu[0]) is float and sp.yaw_rate == 0.25
    assert sp.expires == pytest.approx(10.4)
    for v, yr, ttl in (([math.nan, 0, 0], 0.0, 0.5), ([0, 0], 0.0, 0.5), ([0, 0, 0, 0], 0.0, 0.5),
                       (["a", 0, 0], 0.0, 0.5), (None, 0.0, 0.5), ([0, 0, 0], math.inf, 0.5),
                       ([0, 0, 0], "x", 0.5), ([0, 0, 0], 0.0, 0.0), ([1e308, 1e308, 0], 0.0, 0.5)):
        with pytest.raises(ValueError, match="vehicle 3: bad setpoint"):
            velocity_setpoint(v, yr, ttl, 0.0, 3)


async def test_setpoint_ttl_expires_into_hold():
    port, peer = await fake_vehicle(sysid=1, local_ned=(5.0, -3.0, 0.0))
    v = await links.connect(f"udpin://127.0.0.1:{port}", timeout=5, setpoint_rate=25.0)
    try:
        # world frame = this vehicle's home; ENU east 1 m/s -> NED (0, 1, 0), yaw rate flips sign
        v.offboard.set_velocity_enu([1.0, 0.0, 0.5], yaw_rate=0.2, ttl=0.4)
        v.streamer.start()
        t_set = time.monotonic()
        await asyncio.sleep(1.0)
        await v.streamer.stop()
        sp = [(t - t_set, m) for t, m in peer.setpoints]
        moving = [m for t, m in sp if t < 0.35]
        held = [m for t, m in sp if t > 0.5]
        assert moving and held
        for m in moving:
            assert m.type_mask == 0x5C7 and m.coordinate_frame == 1
            np.testing.assert_allclose([m.vx, m.vy, m.vz, m.yaw_rate], [0.0, 1.0, -0.5, -0.2], atol=1e-4)
        assert all(m.vx == m.vy == m.vz == m.yaw_rate == 0.0 for m in held)
        rate = len(sp) / 1.0
        assert 20 <= rate <= 28, rate
        assert v.streamer.expired == 1
    finally:
        await v.close()
        peer.close()


async def test_signing_both_sides_and_unsigned_dropped():
    key = decode_key("swarm-test-key")
    port, peer = await fake_vehicle(sysid=2, key=key)
    link = await links.MavlinkLink.open(f"udpin://127.0.0.1:{port}", signing_key=key)
    try:
        (sid,) = await link.discover(1, 5)
        v = link.vehicle(sid)
        await v.wait_ready(5)
        await v.action.arm()  # our signed COMMAND_LONG accepted by the signing peer, its signed ACK by us
        assert peer.mav.signing.goodsig_count > 0 and peer.rejected_signature == 0
        assert link.endpoint.stats.rx_bad_signature == 0
        # an unsigned intruder claiming the same sysid is dropped and counted
        intruder = mavlink.MAVLink(None, srcSystem=2, srcComponent=1)
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for _ in range(5):
            s.sendto(
                bytes(mavlink.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3).pack(intruder)),
                ("127.0.0.1", port),
            )
        # and a packet signed with the wrong key
        wrong = mavlink.MAVLink(None, srcSystem=2, srcComponent=1)
        wrong.signing.secret_key, wrong.signing.sign_outgoing = decode_key("other"), True
        wrong.signing.timestamp = int((time.time() - 1420070400) * 1e5)
        s.sendto(
            bytes(mavlink.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3).pack(wrong)),
            ("127.0.0.1", port),
        )
        await asyncio.sleep(0.2)
        s.close()
        assert link.endpoint.stats.rx_bad_signature == 6
        assert (
            not v.telemetry.armed and v.telemetry.mode == "POSCTL"
        )  # the forged armed/OFFBOARD never landed
    finally:
        await link.close()
        peer.close()


async def test_unsigned_vehicle_is_ignored_by_signed_link():
    port, peer = await fake_vehicle(sysid=4)
    link = await links.MavlinkLink.open(f"udpin://127.0.0.1:{port}", signing_key=decode_key("k"))
    try:
        with pytest.raises(links.VehicleTimeout, match="heard 0 of 1"):
            await link.discover(1, 0.5)
        assert link.endpoint.stats.rx_bad_signature > 10
    finally:
        await link.close()
        peer.close()


def test_enable_signing_rejects_short_key():
    ep = MavEndpoint(parse_address("udpin://127.0.0.1:0"), 255, 190)
    with pytest.raises(links.signing.SigningError, match="32 bytes"):
        enable_signing(ep, b"short")


def test_origin_fallbacks_and_priority():
    """No GPS_GLOBAL_ORIGIN / HOME: global fix minus local position, after a grace period."""
    now = [0.0]
    world = links.SwarmOrigin(frames.GeoPoint(*HOME))
    st = links.VehicleState(5, world, clock=lambda: now[0], fallback_origin_after=2.0)
    origin = world.frame.geodetic([10.0, -4.0, 0.0])
    st.update_attitude((1.0, 0.0, 0.0, 0.0))
    st.update_local_position((3.0, 2.0, -5.0), (0.0, 0.0, 0.0))
    here = origin.offset_ned((3.0, 2.0, -5.0))
    geo = frames.GeoPoint.from_int(round(here.lat * 1e7), round(here.lon * 1e7), round(here.alt * 1e3))
    st.update_global_position(geo)
    assert st.pose is None  # waiting for a better origin first
    now[0] = 2.5
    st.update_global_position(geo)
    assert st.origin_source == "global_minus_local"
    np.testing.assert_allclose(st.position_enu, [12.0, -1.0, 5.0], atol=0.03)
    # a GPS_GLOBAL_ORIGIN arriving while disarmed replaces the fallback
    st.set_origin(origin, "gps_global_origin")
    assert st.origin_source == "gps_global_origin" and st.anchor is not None
    np.testing.assert_allclose(st.position_enu, [12.0, -1.0, 5.0], atol=1e-5)
    assert st.age("origin") == 0.0 and st.age("battery") == math.inf
    now[0] = 4.0
    assert st.stale(1.0) and links.VehicleState(6, world).stale(1e9)  # never heard = stale


def test_odometry_carries_the_pose_in_local_ned_only():
    # PX4 v1.14+ sends ODOMETRY with the velocity in LOCAL_NED, earlier versions in BODY_FRD; pose
    # frames other than the EKF's local NED (vision loopback, FRD of arbitrary heading) are not used
    st = links.VehicleState(3, links.SwarmOrigin(frames.GeoPoint(*HOME)))
    seen = []
    st.on_local_position = lambda s: seen.append((s.p_ned.copy(), s.q_ned.copy()))
    yaw = 0.5  # heading: body x points 0.5 rad east of north
    q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    unknown = [math.nan] + [0.0] * 20

    def odometry(frame, child, pos=(1.0, -2.0, -3.0), vel=(1.0, 0.0, 0.5)):
        return mavlink.MAVLink_odometry_message(7_000_000, frame, child, *pos, q, *vel, 0.0, 0.0, 0.1,
                                                unknown, unknown, 0, mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT)

    for frame, child in ((mavlink.MAV_FRAME_LOCAL_FRD, mavlink.MAV_FRAME_LOCAL_NED),
                         (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_FLU)):
        st.apply_mavlink(odometry(frame, child))
    st.apply_mavlink(odometry(mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED, pos=(math.nan, 0, 0)))
    for bad in ([0.0] * 4, [1.0, 1.0, 0.0, 0.0], [math.nan, 0.0, 0.0, 0.0]):  # not a unit quaternion
        st.apply_mavlink(mavlink.MAVLink_odometry_message(7_000_000, 1, 1, 1.0, 2.0, 3.0, bad, 0.0, 0.0, 0.0,
                                                          0.0, 0.0, 0.0, unknown, unknown, 0, 0))
        st.apply_mavlink(mavlink.MAVLink_attitude_quaternion_message(0, *bad, 0.0, 0.0, 0.0))
    assert st.p_ned is None and st.q_ned is None and not (st.odometry or st.quaternion_attitude or seen)
    st.apply_mavlink(odometry(mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED))
    assert st.odometry and st.quaternion_attitude and st.local_time_ms == 7000
    np.testing.assert_allclose(st.v_ned, [1.0, 0.0, 0.5])
    np.testing.assert_allclose(st.rates_frd, [0.0, 0.0, 0.1], atol=1e-7)
    # the tick may start in the position's callback: the attitude of the same sample is already in
    assert len(seen) == 1 and np.allclose(seen[0][0], [1.0, -2.0, -3.0]) and np.allclose(seen[0][1], q)
    st.apply_mavlink(odometry(18, mavlink.MAV_FRAME_BODY_FRD))  # ESTIM_NED, body-FRD velocity (v1.13)
    np.testing.assert_allclose(st.v_ned, [math.cos(yaw), math.sin(yaw), 0.5], atol=1e-6)
    st.apply_mavlink(mavlink.MAVLink_attitude_message(0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0))
    np.testing.assert_allclose(st.q_ned, q, atol=1e-7)  # ATTITUDE does not override it


async def test_tlog_writes_a_loop_pass_at_once_and_loses_nothing(tmp_path):
    # inside a loop the records of one pass go out in one write once the pass is over; without
    # a loop each at once; close writes what is still held; pymavlink reads every record back
    from pymavlink import mavutil

    from links.tlog import TlogWriter
    from links.transport import new_codec

    codec = new_codec(1, 1)
    frames_ = [bytes(codec.pack(mavlink.MAVLink_heartbeat_message(2, 12, 0, i, 4, 3))) for i in range(5)]
    path = tmp_path / "x.tlog"
    w = TlogWriter(path)
    size = [0]

    def grown() -> int:
        new, size[0] = path.stat().st_size - size[0], path.stat().st_size
        return new

    for f in frames_[:3]:
        w.write(f)
    assert grown() == 0  # held for this pass ...
    await asyncio.sleep(0)
    assert grown() == 3 * (8 + len(frames_[0]))  # ... written after it
    w.write(frames_[3])
    w.close()  # what the pass still held
    assert grown() == 8 + len(frames_[0])
    w.write(frames_[4])  # closed: dropped, not raised
    w2 = TlogWriter(path)  # appends
    await asyncio.get_running_loop().run_in_executor(None, w2.write, frames_[4])  # no loop in that thread
    assert grown() == 8 + len(frames_[4])
    w2.close()
    mlog = mavutil.mavlink_connection(str(path))
    got = []
    while (m := mlog.recv_match()) is not None:
        got.append(m.custom_mode)
    assert got == [0, 1, 2, 3, 4]


async def test_tlog_records_both_directions(tmp_path):
    from pymavlink import mavutil

    port, peer = await fake_vehicle(sysid=2)
    path = tmp_path / "flight.tlog"
    swarm = await links.connect_swarm([f"udpin://127.0.0.1:{port}"], timeout=5, tlog=str(path))
    try:
        await swarm.vehicles[0].action.arm()
        await asyncio.sleep(0.2)
    finally:
        await swarm.close()
        peer.close()
    mlog = mavutil.mavlink_connection(str(path))
    types = set()
    while (m := mlog.recv_match()) is not None:
        types.add((m.get_srcSystem(), m.get_type()))
    assert {(255, "COMMAND_LONG"), (255, "HEARTBEAT"), (2, "COMMAND_ACK"), (2, "LOCAL_POSITION_NED")} <= types
