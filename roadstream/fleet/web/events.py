"""Server-Sent Events fan-out for the web map: one bounded queue per connected browser.

The fleet service calls :meth:`EventHub.publish` from its ingest thread (after a batch is
committed); each ``/events`` connection's handler thread takes its events from its own
:class:`Subscription` and writes them to its socket. Nothing a client does can grow memory
or block the fusion:

* at most ``max_clients`` subscriptions at once (:meth:`EventHub.subscribe` returns None
  beyond: the server answers 503);
* each subscription holds at most ``backlog`` events; a client that reads too slowly for
  that is dropped (its handler ends, the browser's EventSource reconnects and reloads the map)
  instead of queueing without bound;
* :meth:`EventHub.publish` never blocks (``put_nowait``).

Events are ``(id, name, data)``: ``id`` a sequence number, ``name`` the SSE event type,
``data`` one line of JSON.

>>> hub = EventHub(max_clients=1, backlog=2)
>>> sub = hub.subscribe()
>>> hub.subscribe() is None
True
>>> hub.publish("segments", '{"features": []}')
1
>>> sub.get(0.1)
(1, 'segments', '{"features": []}')
>>> hub.unsubscribe(sub); hub.clients
0
"""

from __future__ import annotations

import queue
import threading

__all__ = ["CLOSED", "EventHub", "Subscription", "format_event"]

CLOSED = (-1, "", "")
"""What :meth:`Subscription.get` returns once the subscription is dropped or the hub closed."""


def format_event(event_id: int, name: str, data: str) -> bytes:
    """One SSE frame. ``data`` must be one line (JSON is): a newline would split the frame."""
    if "\n" in data or "\r" in data or "\n" in name or "\r" in name:
        raise ValueError("SSE event name and data must be single lines")
    return f"id: {event_id}\nevent: {name}\ndata: {data}\n\n".encode()


class Subscription:
    """One client's bounded event queue (see the module docstring)."""

    def __init__(self, backlog: int) -> None:
        self._q: queue.Queue[tuple[int, str, str]] = queue.Queue(maxsize=max(1, backlog))
        self.dropped = False

    def offer(self, item: tuple[int, str, str]) -> bool:
        """Queue an event; False (and the subscription is dropped) when its backlog is full."""
        if self.dropped:
            return False
        try:
            self._q.put_nowait(item)
            return True
        except queue.Full:
            self.close()
            return False

    def close(self) -> None:
        """Drop it: the next :meth:`get` returns :data:`CLOSED` (queued events are discarded)."""
        self.dropped = True
        while True:
            try:
                self._q.get_nowait()
            except queue.Empty:
                break
        try:
            self._q.put_nowait(CLOSED)
        except queue.Full:  # pragma: no cover - just emptied; a racing offer() sees dropped
            pass

    def get(self, timeout: float) -> tuple[int, str, str] | None:
        """The next event, :data:`CLOSED` when dropped, or None when ``timeout`` s passed without one."""
        if self.dropped:
            return CLOSED
        try:
            return self._q.get(timeout=timeout)
        except queue.Empty:
            return None


class EventHub:
    """Subscriptions of the connected ``/events`` clients; thread-safe."""

    def __init__(self, max_clients: int = 16, backlog: int = 256) -> None:
        if max_clients < 0 or backlog < 1:
            raise ValueError(
                f"EventHub: max_clients must be >= 0 and backlog >= 1, got {max_clients}, {backlog}"
            )
        self.max_clients = int(max_clients)
        self.backlog = int(backlog)
        self._subs: set[Subscription] = set()
        self._lock = threading.Lock()
        self._seq = 0
        self._closed = False
        self.refused = 0  # subscriptions refused (at max_clients)
        self.dropped = 0  # clients dropped for a full backlog

    @property
    def clients(self) -> int:
        with self._lock:
            return len(self._subs)

    @property
    def last_id(self) -> int:
        with self._lock:
            return self._seq

    def subscribe(self) -> Subscription | None:
        """A new subscription, or None when ``max_clients`` are connected (or the hub is closed)."""
        with self._lock:
            if self._closed or len(self._subs) >= self.max_clients:
                self.refused += 1
                return None
            sub = Subscription(self.backlog)
            self._subs.add(sub)
            return sub

    def unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            self._subs.discard(sub)

    def publish(self, name: str, data: str) -> int:
        """Send an event to every subscription (never blocks); returns its id."""
        if "\n" in data or "\r" in data or "\n" in name or "\r" in name:  # here, not in every client's thread
            raise ValueError("SSE event name and data must be single lines")
        with self._lock:
            self._seq += 1
            item = (self._seq, name, data)
            subs = list(self._subs)
        for s in subs:
            if not s.offer(item):
                with self._lock:
                    if s in self._subs:
                        self._subs.discard(s)
                        self.dropped += 1
        return item[0]

    def close(self) -> None:
        """Drop every subscription and refuse new ones (the server is stopping)."""
        with self._lock:
            self._closed = True
            subs = list(self._subs)
            self._subs.clear()
        for s in subs:
            s.close()

    def stats(self) -> dict[str, int]:
        with self._lock:
            return {
                "sse_clients": len(self._subs),
                "sse_max_clients": self.max_clients,
                "sse_refused": self.refused,
                "sse_dropped": self.dropped,
                "sse_events": self._seq,
            }
