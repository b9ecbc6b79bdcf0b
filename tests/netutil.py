"""Tests over real sockets: free UDP ports on 127.0.0.1 (never the real PX4 ports, never
colliding) and waiting for what arrives over them."""

from __future__ import annotations

import asyncio
import socket
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from typing import Any


def free_ports(n: int) -> list[int]:
    """n distinct free UDP ports (bound to 0 and read back)."""
    socks, ports = [], []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


def free_port_block(n: int, offsets: list[int] | None = None, tcp: bool = False) -> int:
    """A base port with n consecutive free UDP ports (the stub sends to base+i), or base + each
    offset free, TCP with ``tcp``: the soak's own."""
    from commander.soak.run import free_port_block as block

    return block(n, offsets, tcp)


async def eventually(pred: Callable[[], bool], timeout: float = 3.0) -> bool:
    """Whether ``pred()`` holds within ``timeout`` s (polled every 20 ms)."""
    t = time.monotonic() + timeout
    while time.monotonic() < t:
        if pred():
            return True
        await asyncio.sleep(0.02)
    return pred()


def wait_until(pred: Callable[[], bool], timeout: float = 5.0, poll: float = 0.005) -> bool:
    """Whether ``pred()`` holds within ``timeout`` s, blocking (for callbacks on other threads,
    such as Zenoh's)."""
    t = time.monotonic() + timeout
    while time.monotonic() < t:
        if pred():
            return True
        time.sleep(poll)
    return pred()


def until_heard(send: Callable[[], object], heard: Callable[[], bool], timeout: float = 10.0,
                every: float = 0.05) -> bool:
    """Whether ``heard()`` holds within ``timeout`` s, ``send()`` called every ``every`` s until it
    does. Over Zenoh a message put before the receiver's subscription has reached the sender's
    session is not delivered, and on a loaded machine that can take longer than any fixed sleep."""
    t = time.monotonic() + timeout
    while True:
        send()
        if wait_until(heard, every):
            return True
        if time.monotonic() >= t:
            return False


def zenoh_declared(src: Any, dst: Any, timeout: float = 10.0) -> bool:
    """Whether every subscriber ``dst`` (a Zenoh session) declared so far is known to ``src``: a
    probe subscriber declared after them on ``dst`` hears a put from ``src`` (a session's
    declarations reach a peer in order)."""
    key = f"probe/{uuid.uuid4().hex}"
    got = threading.Event()
    sub = dst.declare_subscriber(key, lambda _sample: got.set())
    try:
        return until_heard(lambda: src.put(key, b"probe"), got.is_set, timeout)
    finally:
        sub.undeclare()


def zenoh_meshed(sessions: Sequence[Any], timeout: float = 10.0) -> bool:
    """Whether every session knows every other one's subscribers so far (``zenoh_declared``)."""
    return all(zenoh_declared(s, d, timeout) for s in sessions for d in sessions if s is not d)
