"""The repository's Zenoh configuration files load in eclipse-zenoh and do what docs/distributed.md
says (two client sessions meet through a router), and two missions on one Zenoh network do not
hear each other's plans, commands or answers."""

from __future__ import annotations

import asyncio
import json
import socket
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from netutil import wait_until, zenoh_declared

from commander.agent import exchange as ex
from commander.agent import ground as gs

CONFIGS = Path(__file__).resolve().parents[1] / "missions" / "zenoh"


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("name, mode", [("agent-peer", "peer"), ("agent-client", "client"),
                                        ("router", "router")])
def test_the_configuration_files_load(name, mode):
    cfg = ex.zenoh_config(path=CONFIGS / f"{name}.json5")
    assert json.loads(cfg.get_json("mode")) == mode
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    for key in ("listen/endpoints", "connect/endpoints"):
        eps = json.loads(cfg.get_json(key))
        eps = eps if isinstance(eps, list) else [e for v in eps.values() for e in v]
        # (network only on loopback; a router's defaults are [::]:port)
        assert all(e.startswith("tcp/127.0.0.1:") or e.startswith("tcp/[::]:") for e in eps), eps


def test_two_clients_meet_through_a_router_from_the_files():
    port = _port()
    router_cfg = ex.zenoh_config(path=CONFIGS / "router.json5")
    router_cfg.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    clients = []
    for _ in range(2):
        c = ex.zenoh_config(path=CONFIGS / "agent-client.json5")
        c.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        clients.append(c)
    router = zenoh.open(router_cfg)
    a, b = (zenoh.open(c) for c in clients)
    pa, pb = ex.PlanExchange(a, "m", 1, timeout=5.0), ex.PlanExchange(b, "m", 2, timeout=5.0)
    try:
        assert zenoh_declared(a, b)
        now = time.time()
        W = 16
        pa.publish(ex.Plan(1, 7, now, 0.0, np.zeros(8), np.zeros((W, 8)), np.ones((W, 3))))
        assert wait_until(lambda: 1 in pb.fresh(now))
    finally:
        pa.close()
        pb.close()
        b.close()
        a.close()
        router.close()


class _Runner:
    def __init__(self) -> None:
        self.calls: list[str] = []
        self.mission_epoch = None

    async def command(self, name: str) -> tuple[bool, str]:
        self.calls.append(name)
        return True, name


async def test_two_missions_on_one_network_do_not_mix():
    port = _port()
    a = zenoh.open(ex.zenoh_config([f"tcp/127.0.0.1:{port}"]))
    b = zenoh.open(ex.zenoh_config([], [f"tcp/127.0.0.1:{port}"]))
    loop = asyncio.get_running_loop()
    # the same vehicle ids in both missions
    alpha = {v: ex.PlanExchange(a, "alpha", v, timeout=5.0) for v in (1, 2)}
    beta = {v: ex.PlanExchange(b, "beta", v, timeout=5.0) for v in (1, 2)}
    runners = {m: _Runner() for m in ("alpha", "beta")}
    listeners = [gs.CommandListener(a, "alpha", 1, loop, lambda: runners["alpha"]),
                 gs.CommandListener(b, "beta", 1, loop, lambda: runners["beta"])]
    link = gs.GroundLink(b, "alpha")
    try:
        await asyncio.sleep(0.3)
        now = time.time()
        W = 16
        for m, exs in (("alpha", alpha), ("beta", beta)):
            for v, x in exs.items():
                x.publish(ex.Plan(v, 10, now, 0.0, np.zeros(8), np.zeros((W, 8)),
                                  np.full((W, 3), 100.0 if m == "beta" else 0.0)))
        assert wait_until(lambda: 2 in alpha[1].fresh(now) and 2 in beta[1].fresh(now))
        await asyncio.sleep(0.2)
        assert float(alpha[1].fresh(now)[2].positions[0, 0]) == 0.0  # alpha's own, not beta's
        assert float(beta[1].fresh(now)[2].positions[0, 0]) == 100.0
        acks = await link.send("land", [1], every=0.1)
        assert acks[1] is not None and acks[1].ok
        await asyncio.sleep(0.3)
        assert runners["alpha"].calls == ["land_all"] and runners["beta"].calls == []
        assert all(x.rejected == 0 for x in (*alpha.values(), *beta.values()))
    finally:
        link.close()
        for x in (*listeners, *alpha.values(), *beta.values()):
            x.close()
        b.close()
        a.close()


@pytest.mark.parametrize("name", ["a/plan", "swarm*", "x$y", "", "a?b", "a#b"])
def test_a_mission_name_that_is_no_single_key_chunk_is_refused(name):
    with pytest.raises(ValueError, match="mission name"):
        ex.check_mission_name(name)
