"""The plan exchange over real Zenoh sessions on loopback: the message, the freshest plan of each
neighbour, a silent neighbour leaving and rejoining, malformed payloads rejected."""

from __future__ import annotations

import dataclasses
import logging
import socket
import time

import numpy as np
import pytest
import zenoh
from netutil import until_heard, wait_until, zenoh_declared

from commander.agent import exchange as ex
from commander.agent.exchange_faults import Cut, ExchangeFaultError, ExchangeFaults, ReceiveFaults


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _plan(vehicle: int, tick: int, stamp: float, W: int = 16, seed: int = 0) -> ex.Plan:
    rng = np.random.default_rng(seed)
    return ex.Plan(vehicle, tick, stamp, 0.0, rng.normal(size=8), rng.normal(size=(W, 8)),
                   rng.normal(size=(W, 3)))


def routed(pub: ex.PlanExchange, sub: ex.PlanExchange, vehicle: int) -> None:
    """Until ``sub`` has heard ``vehicle`` on ``pub`` (``netutil.until_heard``): a probe of tick 0,
    older than every test plan."""
    assert until_heard(lambda: pub.publish(_plan(vehicle, 0, time.time())), lambda: bool(sub.latencies)), \
        f"no plan of vehicle {vehicle} routed within 10 s"
    sub.latencies.clear()
    sub.skews.clear()


def hears(sub: ex.PlanExchange, vehicle: int, tick: int, now: float) -> bool:
    """Whether ``sub`` comes to hold ``vehicle``'s plan of ``tick`` as its freshest (5 s at most)."""
    return wait_until(lambda: getattr(sub.fresh(now).get(vehicle), "tick", None) == tick)


@pytest.fixture
def sessions():
    port = _free_tcp_port()
    a = zenoh.open(ex.zenoh_config([f"tcp/127.0.0.1:{port}"]))
    b = zenoh.open(ex.zenoh_config([], [f"tcp/127.0.0.1:{port}"]))
    # connected before a test publishes: a plan published before the peers meet is never delivered
    # (b's connect can be retried later than a test's short sleep on a busy machine)
    assert wait_until(lambda: str(b.info.zid()) in {str(z) for z in a.info.peers_zid()}, 10.0), \
        f"the two Zenoh sessions did not connect over tcp/127.0.0.1:{port} within 10 s"
    yield a, b
    b.close()
    a.close()


def test_encode_decode_round_trip_and_size():
    p = _plan(3, 42, 1000.5, seed=1)
    data = ex.encode(p)
    assert len(data) == 36 + 8 * (8 + 11 * 16)  # 1508 bytes for H = 15
    q = ex.decode(data)
    assert (q.vehicle, q.tick, q.stamp, q.solved, q.sweep) == (3, 42, 1000.5, True, 0)
    assert ex.decode(ex.encode(dataclasses.replace(p, sweep=2))).sweep == 2
    np.testing.assert_array_equal(q.errors, p.errors)
    np.testing.assert_array_equal(q.positions, p.positions)
    np.testing.assert_array_equal(q.state, p.state)
    e, pos = q.shifted(1)
    np.testing.assert_array_equal(e[:-1], p.errors[1:])
    np.testing.assert_array_equal(e[-1], p.errors[-1])
    np.testing.assert_array_equal(pos[0], p.positions[1])


@pytest.mark.parametrize("data, why", [
    (b"", "shorter than"),
    (b"XXXX" + bytes(40), "not a plan message"),
    (ex.encode(_plan(1, 1, 1.0))[:-8], "bytes for 16 stages"),
    (ex.encode(_plan(1, 1, 1.0))[:4] + b"\x09" + ex.encode(_plan(1, 1, 1.0))[5:], "version 9"),
])
def test_decode_rejects_malformed_payloads(data, why):
    with pytest.raises(ex.BadPlan, match=why):
        ex.decode(data)


def test_decode_rejects_non_finite_numbers():
    p = _plan(1, 1, 1.0)
    p.errors[3, 2] = np.nan
    with pytest.raises(ex.BadPlan, match="non-finite"):
        ex.decode(ex.encode(p))


def test_plans_cross_two_sessions_freshest_kept_and_garbage_rejected(sessions, caplog):
    a, b = sessions
    pa = ex.PlanExchange(a, "m", 1, timeout=1.0)
    pb = ex.PlanExchange(b, "m", 2, timeout=1.0)
    raw = a.declare_publisher(ex.plan_key("m", 1))
    try:
        routed(pa, pb, 1)
        routed(pb, pa, 2)
        now = time.time()
        for k in range(3):
            pa.publish(_plan(1, 10 + k, now, seed=k))
        assert hears(pb, 1, 12, now)
        assert pb.fresh(now, before=12)[1].tick == 11  # Jacobi: the last tick's, not this one's
        pb.publish(_plan(2, 12, now + 0.001))
        assert hears(pa, 2, 12, now)
        # an older tick arriving late does not replace the freshest
        pa.publish(_plan(1, 5, now))
        time.sleep(0.1)
        assert pb.fresh(now)[1].tick == 12
        with caplog.at_level(logging.WARNING, logger=ex.__name__):
            raw.put(b"definitely not a plan message at all, no")
            raw.put(ex.encode(_plan(3, 1, now)))  # claims vehicle 3 on vehicle 1's key
            assert wait_until(lambda: pb.rejected == 2)
        assert "not a plan message" in caplog.text and "claims vehicle 3" in caplog.text
        assert pb.fresh(now)[1].tick == 12  # still there, nothing crashed
        assert pb.latencies and max(pb.latencies) < 0.5
        assert pa.skews and abs(pa.skews[0] - 0.001) < 1e-6  # vehicle 2's tick 12 stamp vs vehicle 1's
    finally:
        raw.undeclare()
        pa.close()
        pb.close()


def test_silent_neighbour_leaves_once_and_rejoins(sessions, caplog):
    a, b = sessions
    pa = ex.PlanExchange(a, "m", 1, timeout=0.5)
    pb = ex.PlanExchange(b, "m", 2, timeout=0.5)
    try:
        routed(pa, pb, 1)
        t0 = time.time()
        pa.publish(_plan(1, 1, t0))
        assert hears(pb, 1, 1, t0)
        with caplog.at_level(logging.INFO, logger=ex.__name__):
            assert 1 not in pb.fresh(t0 + 0.6)
            assert 1 not in pb.fresh(t0 + 0.7)
            assert caplog.text.count("vehicle 1 silent") == 1
            pa.publish(_plan(1, 5, t0 + 0.8))
            assert wait_until(lambda: 1 in pb.fresh(t0 + 0.9))
        assert "vehicle 1 heard again: it rejoins" in caplog.text
    finally:
        pa.close()
        pb.close()


# ---------------------------------------------------------------------------- the fault layer
def test_exchange_faults_parse_and_name_the_bad_field():
    f = ExchangeFaults.from_mapping({"delay": 0.05, "loss": 0.05, "seed": 3,
                                     "cut": [{"vehicle": 3, "start": 4, "end": 9}, {"vehicle": 5}]})
    assert (f.delay, f.loss, f.seed, f.active) == (0.05, 0.05, 3, True)
    assert f.cut == (Cut(3, 4.0, 9.0), Cut(5, 0.0, float("inf")))
    assert not ExchangeFaults.from_mapping(None).active
    for raw, why in [
        ([1], "exchange_faults: expected a mapping"),
        ({"dely": 1}, "exchange_faults: dely: unknown field"),
        ({"delay": -0.1}, "exchange_faults: delay: -0.1 outside"),
        ({"loss": 1.5}, "exchange_faults: loss: 1.5 outside"),
        ({"loss": "lots"}, "exchange_faults: loss: expected a finite number"),
        ({"seed": 1.5}, "exchange_faults: seed: expected an integer"),
        ({"cut": {"vehicle": 1}}, r"exchange_faults: cut: expected a list"),
        ({"cut": [{"vehicle": 0}]}, r"exchange_faults: cut\[0\]: vehicle: expected a system id"),
        ({"cut": [{"vehicle": 2, "start": 5, "end": 5}]}, r"cut\[0\]: end: 5 s is not after start"),
        ({"cut": [{"start": 5}]}, r"cut\[0\]: expected \{vehicle"),
    ]:
        with pytest.raises(ExchangeFaultError, match=why):
            ExchangeFaults.from_mapping(raw)


def test_receive_faults_delay_lose_and_cut_reproducibly():
    f = ExchangeFaults(delay=0.05, jitter=0.01, loss=0.05, cut=(Cut(3, 2.0, 4.0),), seed=7)
    a, b = ReceiveFaults(f, me=1, epoch=100.0), ReceiveFaults(f, me=1, epoch=100.0)
    times = [100.0 + 0.01 * k for k in range(2000)]
    out = [a.admit(2, t) for t in times]
    assert out == [b.admit(2, t) for t in times]  # the same agent and seed draw the same
    kept = [(t, at) for t, at in zip(times, out, strict=True) if at is not None]
    assert 0.03 < 1 - len(kept) / len(times) < 0.07  # 5 % lost
    assert all(0.05 <= at - t <= 0.06 for t, at in kept)
    other = ReceiveFaults(f, me=2, epoch=100.0)
    assert [other.admit(2, t) is None for t in times] != [at is None for at in out]  # its own draw
    c = ReceiveFaults(ExchangeFaults(cut=(Cut(3, 2.0, 4.0),)), me=1, epoch=100.0)
    assert [c.admit(3, 100.0 + s) is None for s in (1.9, 2.0, 3.9, 4.0)] == [False, True, True, False]
    assert c.admit(4, 103.0) == 103.0  # only the cut vehicle
    assert c.counts() == {"received": 5, "lost": 0, "cut": 2}


def test_a_delayed_plan_is_not_seen_before_it_is_due_and_a_lost_one_never(sessions):
    a, b = sessions
    pa = ex.PlanExchange(a, "m", 1, timeout=5.0)
    late = ex.PlanExchange(b, "m", 2, timeout=5.0, faults=ReceiveFaults(ExchangeFaults(delay=0.4), 2))
    lossy = ex.PlanExchange(b, "m", 3, timeout=5.0, faults=ReceiveFaults(ExchangeFaults(loss=1.0), 3))
    try:
        assert zenoh_declared(a, b)
        sent = time.time()
        pa.publish(_plan(1, 1, sent))
        assert wait_until(lambda: late.faults.received == 1 and lossy.faults.received == 1)
        assert 1 not in late.fresh()  # received, not yet due
        assert wait_until(lambda: 1 in late.fresh())
        assert time.time() - sent >= 0.4
        assert min(late.latencies) >= 0.4  # the latency the agent sees includes the delay
        assert 1 not in lossy.fresh() and lossy.faults.counts()["lost"] == 1
    finally:
        for p in (pa, late, lossy):
            p.close()


def test_a_sweep_waits_for_its_neighbours_provisional_plans_and_no_longer_than_told(sessions):
    a, b = sessions
    p1, p3 = ex.PlanExchange(a, "m", 1, timeout=5.0), ex.PlanExchange(a, "m", 3, timeout=5.0)
    me = ex.PlanExchange(b, "m", 2, timeout=5.0, faults=ReceiveFaults(ExchangeFaults(delay=0.3), 2))
    try:
        routed(p1, me, 1)
        now = time.time()
        p1.publish(_plan(1, 7, now))  # tick 7's final plan ...
        p1.publish(dataclasses.replace(_plan(1, 8, now, seed=1), sweep=1))  # ... and tick 8's sweep 1
        p3.publish(dataclasses.replace(_plan(3, 7, now, seed=2), sweep=1))  # (an older tick's)
        t0 = time.time()
        got = me.sweep(8, 1, [1], until=t0 + 5.0)
        waited = time.time() - t0
        assert set(got) == {1} and got[1].sweep == 1 and got[1].tick == 8
        np.testing.assert_array_equal(got[1].errors, _plan(1, 8, now, seed=1).errors)
        assert waited >= 0.25  # (not before it is due: the fault layer's 0.3 s delay)
        assert me.fresh(now)[1].tick == 7  # a provisional plan is never a vehicle's freshest
        t0 = time.time()
        got = me.sweep(8, 1, [1, 3], until=t0 + 0.5)  # vehicle 3 sends no sweep 1 of tick 8
        assert set(got) == {1} and 0.45 <= time.time() - t0 < 2.0
        # a neighbour's next sweep may come before this agent reads its last one: both kept
        p1.publish(dataclasses.replace(_plan(1, 8, now, seed=3), sweep=2))
        assert me.sweep(8, 2, [1], until=time.time() + 5.0)[1].sweep == 2
        assert me.sweep(8, 1, [1], until=time.time())[1].sweep == 1
        assert me.sweep(8, 3, [1], until=time.time()) == {}  # (a sweep not sent)
        p1.publish(dataclasses.replace(_plan(1, 9, now, seed=4), sweep=1))  # a new tick's replace them
        assert me.sweep(9, 1, [1], until=time.time() + 5.0)[1].tick == 9
        assert me.sweep(8, 2, [1], until=time.time()) == {}
    finally:
        for p in (p1, p3, me):
            p.close()


def test_an_exchange_that_hears_some_vehicles_gets_only_their_plans(sessions):
    # a large swarm's agent subscribes to the plan keys of the vehicles it hears, not to every one
    a, b = sessions
    p1, p3 = ex.PlanExchange(a, "m", 1, timeout=5.0), ex.PlanExchange(a, "m", 3, timeout=5.0)
    near = ex.PlanExchange(b, "m", 2, timeout=5.0, heard=[1])
    try:
        assert zenoh_declared(a, b)
        now = time.time()
        p3.publish(_plan(3, 1, now))
        p1.publish(_plan(1, 1, now))
        assert wait_until(lambda: 1 in near.fresh(now))
        time.sleep(0.2)
        assert set(near.fresh(now)) == {1}  # vehicle 3's plan never reached it
        assert near.rejected == 0
    finally:
        for p in (p1, p3, near):
            p.close()


def test_a_solved_plan_replaces_a_hold_plan_of_the_same_tick(sessions):
    # an agent's beacon (a hold plan) and its solver's first plan can carry the same tick index
    # as its Net-MPC starts; the solved one, which says where the vehicle is going, is kept (the
    # beacon's kept instead put a three-sweep circle flight's vehicle 0.12 m behind where it was,
    # its neighbour's sphere of it behind it), while a repeat of a solved plan is still dropped
    a, b = sessions
    pa = ex.PlanExchange(a, "m", 1, timeout=1.0)
    pb = ex.PlanExchange(b, "m", 2, timeout=1.0)
    try:
        routed(pa, pb, 1)
        now = time.time()
        hold = dataclasses.replace(_plan(1, 20, now, seed=1), solved=False)
        pa.publish(hold)
        assert hears(pb, 1, 20, now)
        pa.publish(_plan(1, 20, now + 0.05, seed=2))
        assert wait_until(lambda: pb.fresh(now)[1].solved), "the hold plan was kept"
        np.testing.assert_array_equal(pb.fresh(now)[1].positions, _plan(1, 20, now, seed=2).positions)
        pa.publish(_plan(1, 20, now + 0.1, seed=3))  # (a repeat of a solved plan)
        pa.publish(dataclasses.replace(_plan(1, 20, now + 0.1, seed=4), solved=False))
        time.sleep(0.2)
        np.testing.assert_array_equal(pb.fresh(now)[1].positions, _plan(1, 20, now, seed=2).positions)
    finally:
        pa.close()
        pb.close()
