"""One vehicle's boot clock mapped onto the commander's monotonic clock, by MAVLink TIMESYNC.

A pose's age must count from when the autopilot sampled it, not from when its datagram came:
a starved simulator, a loaded ground station or a slow link delivers old poses that look fresh.
The autopilot stamps each pose in its boot clock (ODOMETRY ``time_usec``, LOCAL_POSITION_NED
``time_boot_ms``); :class:`ClockSync` maps that clock onto ours.

The protocol is PX4's and MAVSDK's: we send TIMESYNC with ``tc1 = 0`` and ``ts1`` = our clock
(ns); the vehicle answers ``tc1`` = its boot clock (ns) and ``ts1`` echoed. The vehicle's clock
at the round trip's midpoint is ``tc1``, with an error of at most half the round trip (half the
difference of the two legs). As in PX4's ``Timesync`` a long round trip is not used: its midpoint
is not known well enough. Long is relative to the link, as in NTP's clock filter: a round trip
up to ``RTT_OK`` is always used, a longer one only when it is within ``RTT_SLACK`` of the
shortest of the last ``RTT_MEMORY`` (the link's own latency, a telemetry radio's 50-150 ms, not
a queue or a stall on one leg), and never one over ``MAX_RTT``. A sample more than
``MAX_DEVIATION`` off the current estimate is an outlier, and
``RESET_AFTER`` outliers in a row are a clock jump (the vehicle rebooted): the estimate starts
again. Unlike PX4 the rate of the two clocks is fitted too (over the last ``WINDOW`` samples): a
PX4 SITL on a loaded machine runs its boot clock at 0.81-1.0 of real time (the six SIH instances
of the recorded hexagon flight), a stub at its ``speed``; an offset alone is off by a second
within ten.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)

RTT_OK = 0.05  # s: a round trip this short is used whatever came before (PX4: 10 ms)
RTT_SLACK = 0.02  # s: a longer one is used within this of the shortest recent round trip ...
RTT_MEMORY = 50  # ... of the last this many answers (10 s at the request rate) ...
MAX_RTT = 0.2  # s: ... and never over this (the vehicle's clock up to half of it off)
MAX_DEVIATION = 0.1  # s a sample may lie off the estimate before it is an outlier (PX4's)
RESET_AFTER = 5  # outliers in a row: the vehicle's clock jumped (a reboot), start again
WINDOW = 10  # samples the offset and the rate are fitted over (2 s at the request rate)
MIN_RATE_SPAN = 0.5  # s of our clock the window must span before a rate is fitted (else 1)
RATE_LIMITS = (0.1, 10.0)  # vehicle seconds per our second believed; others keep the last rate
VALID_FOR = 10.0  # s after the last sample taken the mapping is still used
PENDING = 16  # requests remembered: a reply must echo one of them, once
REQUEST_HZ = 5.0  # requests a second per vehicle (PX4 sends its own at 10 Hz)


class ClockSync:
    """The map from one vehicle's boot clock (s) to ours (``clock``, s), from TIMESYNC round
    trips. ``to_local`` is None until the round trips taken span MIN_RATE_SPAN s, and from
    ``VALID_FOR`` s after the last."""

    def __init__(self, name: str = "vehicle", clock: Callable[[], float] = time.monotonic) -> None:
        self.name = name
        self.clock = clock
        self._pending: deque[int] = deque(maxlen=PENDING)  # ts1 (ns) of our requests not answered
        self._window: deque[tuple[float, float, float]] = deque(maxlen=WINDOW)  # (ours, theirs, rtt)
        self._rtts: deque[float] = deque(maxlen=RTT_MEMORY)  # every answer's round trip, used or not
        self._fit: tuple[float, float, float] | None = None  # (our mean, their mean, rate)
        self._fitted = False  # a rate was fitted (until then, nothing is mapped)
        self._rate = 1.0
        self._taken_at = -math.inf
        self._outliers = 0
        self.samples = 0  # round trips taken
        self.rejected_rtt = 0  # answers whose round trip was too long
        self.rejected_outliers = 0  # answers off the estimate (a clock jump resets after a few)
        self.unmatched = 0  # answers echoing no request of ours (old, repeated or forged)
        self.resets = 0
        self.last_rtt = math.nan

    # ------------------------------------------------------------------ protocol
    def request(self) -> int:
        """``ts1`` (ns, our clock) of a new request; remembered until answered."""
        ts1 = int(self.clock() * 1e9)
        if self._pending and ts1 <= self._pending[-1]:
            ts1 = self._pending[-1] + 1  # (unique, so that one answer matches one request)
        self._pending.append(ts1)
        return ts1

    def expect(self, ts1: int) -> None:
        """Take ``ts1`` (ns, our clock) as a request of ours: one request broadcast on a shared
        link (links.vehicle.MavlinkLink) is answered by every vehicle on it."""
        if ts1 not in self._pending:
            self._pending.append(ts1)

    def on_reply(self, tc1: int, ts1: int) -> bool:
        """An answer to one of our requests (``tc1`` their clock, ns): whether it was taken."""
        if ts1 not in self._pending or tc1 <= 0:
            self.unmatched += 1
            return False
        self._pending.remove(ts1)
        return self.add_sample(ts1 * 1e-9, tc1 * 1e-9, self.clock())

    # ------------------------------------------------------------------ estimate
    def add_sample(self, sent: float, theirs: float, received: float) -> bool:
        """One round trip: sent and received in our clock, ``theirs`` the vehicle's clock when it
        answered (all s). Whether it was taken into the estimate."""
        rtt = received - sent
        if 0.0 <= rtt:
            self._rtts.append(rtt)
        if not (0.0 <= rtt <= MAX_RTT and math.isfinite(theirs)) or (
                rtt > RTT_OK and rtt > min(self._rtts) + RTT_SLACK):
            self.rejected_rtt += 1
            return False
        mid = sent + 0.5 * rtt
        predicted = self.to_local(theirs, mid)
        if predicted is not None and abs(predicted - mid) > MAX_DEVIATION:  # (once fitted)
            self._outliers += 1
            self.rejected_outliers += 1
            if self._outliers < RESET_AFTER:
                return False
            self.reset(f"{RESET_AFTER} TIMESYNC answers in a row {predicted - mid:+.3f} s off the estimate")
        self._outliers = 0
        first = not self._fitted
        self._window.append((mid, theirs, rtt))
        self._refit()
        self._taken_at, self.last_rtt = mid, rtt
        self.samples += 1
        if first and self._fitted:
            log.info("%s: clock offset by TIMESYNC %+.3f s (round trip %.1f ms): pose ages count from "
                     "its stamps", self.name, mid - theirs, rtt * 1e3)
        return True

    def _refit(self) -> None:
        w = self._window
        n = len(w)
        ours = sum(s[0] for s in w) / n
        theirs = sum(s[1] for s in w) / n
        span = w[-1][0] - w[0][0]
        if n >= 3 and span >= MIN_RATE_SPAN:
            sxx = sum((s[0] - ours) ** 2 for s in w)
            sxy = sum((s[0] - ours) * (s[1] - theirs) for s in w)
            rate = sxy / sxx
            if RATE_LIMITS[0] <= rate <= RATE_LIMITS[1]:
                self._rate, self._fitted = rate, True
        self._fit = (ours, theirs, self._rate)

    def reset(self, why: str) -> None:
        """Forget the estimate (the vehicle's clock jumped): ages count from arrival until the
        next round trip."""
        if self._fit is not None:
            log.warning("%s: clock offset reset (%s)", self.name, why)
            self.resets += 1
        self._window.clear()
        self._fit, self._fitted, self._rate, self._outliers = None, False, 1.0, 0

    # ------------------------------------------------------------------ use
    def to_local(self, theirs: float, now: float | None = None) -> float | None:
        """The vehicle's clock reading ``theirs`` (s) in ours, or None while unknown: before the
        window spans MIN_RATE_SPAN (the rate is not known), or VALID_FOR s after the last sample."""
        fit = self._fit
        if fit is None or not self._fitted:
            return None
        if (self.clock() if now is None else now) - self._taken_at > VALID_FOR:
            return None
        ours, mean_theirs, rate = fit
        return ours + (theirs - mean_theirs) / rate

    @property
    def known(self) -> bool:
        return self.to_local(0.0) is not None

    @property
    def offset(self) -> float:
        """Our clock minus theirs (s) at the last sample taken; NaN while unknown."""
        if self._fit is None or not self._fitted:
            return math.nan
        ours, theirs, rate = self._fit
        return self._taken_at - (theirs + (self._taken_at - ours) * rate)

    @property
    def rate(self) -> float:
        """Vehicle seconds per our second (1 for real hardware; a loaded SITL runs slower)."""
        return self._rate

    def summary(self) -> dict[str, Any]:
        """A JSON-friendly snapshot (dashboard)."""
        known = self.known
        return {
            "known": known,
            "offset": round(self.offset, 4) if known else None,
            "rate": round(self._rate, 4),
            "rtt_ms": round(self.last_rtt * 1e3, 2) if math.isfinite(self.last_rtt) else None,
            "samples": self.samples,
            "rejected": self.rejected_rtt + self.rejected_outliers + self.unmatched,
            "resets": self.resets,
        }
