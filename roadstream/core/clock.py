"""Injected clocks: the runtime paces sources with them; stages never read the wall clock.

Stream time is the time axis of the samples (int ns). A clock maps it to "when may a
sample be released":

* :class:`RealtimeClock` anchors the first sample time to the wall clock and releases
  every later sample at its own time (live runs, 100 Hz paced).
* :class:`FastClock` releases everything at once (replay, ``--fast``); its ``now_ns``
  is the latest released sample time, so stream time advances with the data.

>>> c = FastClock()
>>> c.due(5_000_000_000), c.now_ns()
(True, 0)
>>> c.advance(5_000_000_000); c.now_ns()
5000000000
"""

from __future__ import annotations

import threading
import time

__all__ = ["Clock", "RealtimeClock", "FastClock"]


class Clock:
    """Base clock. ``realtime`` tells the runtime whether to pace sources and catch up."""

    realtime: bool = False

    def now_ns(self) -> int:
        """Current stream time in ns."""
        raise NotImplementedError

    def due(self, t_ns: int) -> bool:
        """True when a sample stamped ``t_ns`` may be released now."""
        raise NotImplementedError

    def advance(self, t_ns: int) -> None:
        """Tell the clock a sample stamped ``t_ns`` was released (anchors realtime clocks)."""

    def wait_until(self, t_ns: int, wake: threading.Event, max_wait_s: float = 0.02) -> None:
        """Sleep until ``t_ns`` is due, ``wake`` is set, or ``max_wait_s`` passed."""


class FastClock(Clock):
    """As fast as possible: every sample is due at once."""

    realtime = False

    def __init__(self) -> None:
        self._now = 0

    def now_ns(self) -> int:
        return self._now

    def due(self, t_ns: int) -> bool:
        return True

    def advance(self, t_ns: int) -> None:
        if t_ns > self._now:
            self._now = t_ns


class RealtimeClock(Clock):
    """Wall-clock pacing: a sample is due when ``wall - wall0 >= t - t0`` (``speed`` scales).

    The first sample released anchors ``t0``; ``wall`` is ``time.monotonic_ns`` (or the
    injected ``monotonic_ns`` callable, for tests).
    """

    realtime = True

    def __init__(self, speed: float = 1.0, monotonic_ns=time.monotonic_ns) -> None:
        if speed <= 0:
            raise ValueError(f"clock speed must be > 0, got {speed}")
        self.speed = speed
        self._mono = monotonic_ns
        self._t0: int | None = None
        self._wall0 = 0

    def _anchor(self, t_ns: int) -> None:
        self._t0 = t_ns
        self._wall0 = self._mono()

    def now_ns(self) -> int:
        if self._t0 is None:
            return 0
        return self._t0 + int((self._mono() - self._wall0) * self.speed)

    def due(self, t_ns: int) -> bool:
        if self._t0 is None:
            self._anchor(t_ns)
            return True
        return t_ns <= self.now_ns()

    def wait_until(self, t_ns: int, wake: threading.Event, max_wait_s: float = 0.02) -> None:
        if self._t0 is None:
            return
        dt_s = (t_ns - self.now_ns()) / self.speed / 1e9
        if dt_s > 0:
            wake.wait(min(dt_s, max_wait_s))
