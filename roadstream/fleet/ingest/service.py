"""``fleet-ingest``'s service: link frames from Zenoh into vehicle slots, the estimator per tick, estimates
out.

Its parts: :mod:`.tables` (frames into the tick's input tables), :mod:`.publish` (estimates out),
:mod:`.claims` (the other shards' claims). See :mod:`roadstream.fleet.ingest` for the frame rules and
limits, :mod:`.shard` for how several processes split a fleet (``shard``, ``vehicles``: the frames of
other shards' vehicles are dropped by their key, before their payload is copied or decoded)."""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np

from roadstream.core.batch import Batch

from .claims import ShardClaims
from .estimator import ESTIMATE_COLUMNS, FleetEstimator, FleetOutput, FleetParams, IngestError
from .publish import EstimatePublishing
from .shard import ShardRegistry, ShardSpec, VehicleFilter, check_disjoint, vehicle_selector
from .tables import Plan, collect_tables, concat_any, plan

log = logging.getLogger("roadstream.fleet.ingest")


_PRESSURE_IDLE_S = 10.0  # while every slot is taken, a vehicle this long without a frame makes room
_DUP_WINDOW = 64  # a seq at most this far below the next expected is a duplicate; further: another stream


class _Stream:
    """A vehicle's input stream as fleet-ingest follows it."""

    __slots__ = ("cand", "cand_next", "cand_stream", "ending", "next", "rows", "seen", "stream", "tick")

    def __init__(self, seq: int, stream: str, now: float) -> None:
        self.next = seq  # the seq expected next
        self.stream = stream  # its stream id ("" when the sender gives none)
        self.seen = now  # the clock at its last fitting frame
        self.ending = False  # ends this tick (end frame, idle, replaced)
        self.cand: list[tuple[str, bytes]] | None = None  # consecutive frames that do not fit: a new stream?
        self.cand_stream = ""
        self.cand_next = 0
        self.tick = -1  # the tick the rows below were counted in
        self.rows = 0  # rows taken this tick (max_tick_rows)


class FleetIngestService(EstimatePublishing, ShardClaims):
    """Subscribes to every vehicle's link frames, estimates all vehicles per tick, publishes the estimates.

    ``start()`` declares the subscriber and starts the tick thread; ``stop()`` ends both.
    ``stats`` counts frames, samples, errors, lost frames and ticks; ``timers`` holds the
    CPU seconds (per-thread CPU time, so waiting for the GIL is not counted) spent receiving
    (``receive``: taking the samples off Zenoh), decoding (``decode``: header layouts, sequence
    numbers), building the tick's input tables (``collect``), in each kernel
    (``estimator.timers``) and encoding + publishing. ``errors`` keeps the last 100 error messages.

    The per-frame path is kept small: ``handler="fifo"`` (default) lets Zenoh queue the samples
    in a FIFO channel that the tick thread drains (no Python runs in Zenoh's threads);
    ``handler="callback"`` appends (vehicle, payload) in a Zenoh callback. Either way a frame is
    decoded in the tick with its cached layout (:class:`roadstream.io.frame_fast.FrameDecoder`),
    and the frames of one layout go into the input tables in one numpy copy per column; the
    estimate frames are written from the output tables with a cached header
    (:class:`roadstream.io.frame_fast.EstimateEncoder`), byte for byte what encode_frame gives.
    """

    def __init__(self, session: Any, link: str = "main", tick_s: float = 0.1,
                 params: FleetParams | None = None, port: str = "estimate", out_name: str = "fleet",
                 handler: str = "fifo",
                 fifo_capacity: int = 1 << 17, publish: str = "session", *, max_vehicles: int = 5000,
                 idle_timeout_s: float = 300.0, max_seq_jump: int = 1000, resync_frames: int = 3,
                 max_frame_rows: int = 2000, max_tick_rows: int = 2000, clock: Any = time.monotonic,
                 shard: ShardSpec | None = None, vehicles: Sequence[str] = (), claims: bool = True,
                 claim_grace_s: float = 5.0) -> None:
        from roadstream.io.frame_fast import EstimateEncoder, FrameDecoder

        if handler not in ("fifo", "callback"):
            raise ValueError(f"fleet-ingest: handler {handler!r} unknown; known: fifo, callback")
        if publish not in ("session", "publisher"):
            raise ValueError(f"fleet-ingest: publish {publish!r} unknown; known: session, publisher")
        for name, v, lo in (("max_vehicles", max_vehicles, 1), ("max_seq_jump", max_seq_jump, 1),
                            ("resync_frames", resync_frames, 1), ("max_frame_rows", max_frame_rows, 1),
                            ("max_tick_rows", max_tick_rows, 1)):
            if not isinstance(v, int) or v < lo:
                raise ValueError(f"fleet-ingest: {name} must be an integer >= {lo}, got {v!r}")
        if not idle_timeout_s > 0:
            raise ValueError(f"fleet-ingest: idle_timeout_s must be > 0, got {idle_timeout_s!r}")
        if not (isinstance(claim_grace_s, (int, float)) and math.isfinite(claim_grace_s)
                and claim_grace_s > 0):
            raise ValueError(f"fleet-ingest: claim_grace_s must be a finite number > 0, got "
                             f"{claim_grace_s!r}")
        if shard is not None and not isinstance(shard, ShardSpec):
            raise ValueError(f"fleet-ingest: shard must be a ShardSpec (ShardSpec.parse('I/N')), got "
                             f"{shard!r}")
        selectors = [vehicle_selector(v, link) for v in vehicles]  # ValueError naming the selector
        check_disjoint(selectors)
        if max_frame_rows > max_tick_rows:
            raise ValueError(f"fleet-ingest: max_frame_rows {max_frame_rows} must not exceed max_tick_rows "
                             f"{max_tick_rows} (a frame must fit a tick)")
        self.publish = publish
        self._declared: list[Any] = []
        self.session = session
        self.link = link
        self.tick_s = float(tick_s)
        self.port = port
        self.out_name = out_name
        self.handler = handler
        self.fifo_capacity = int(fifo_capacity)
        self.max_vehicles = max_vehicles
        self.idle_timeout_s = float(idle_timeout_s)
        self.max_seq_jump = max_seq_jump
        self.resync_frames = resync_frames
        self.max_frame_rows = max_frame_rows
        self.max_tick_rows = max_tick_rows
        self.clock = clock
        self.estimator = FleetEstimator(params)
        self.filter = VehicleFilter(shard, tuple(selectors))
        self.keys = selectors or [f"roadstream/@v1/vehicle/*/link/{link}"]  # one subscriber each
        self.key = self.keys[0]
        self.claims = bool(claims)
        self.claim_grace_s = float(claim_grace_s)
        self.registry: ShardRegistry | None = None  # start() declares it (liveliness: claims, instances)
        self.stats = {"frames": 0, "samples_in": 0, "samples_out": 0, "frames_out": 0, "errors": 0, "lost": 0,
                      "duplicates": 0, "ticks": 0, "late_ticks": 0, "ended": 0, "max_backlog": 0,
                      # rejections (each also counted in "errors" where it is logged):
                      "bad_frames": 0,  # frames that do not decode (FrameError): that frame only
                      "refused": 0,  # frames of a new vehicle while max_vehicles streams are open / a bad id
                      "evicted": 0,  # vehicles ended after idle_timeout_s without a frame (slot freed)
                      "seq_rejected": 0,  # frames outside the stream's seq window or of another stream id
                      "eos_ignored": 0,  # end frames of another stream / outside the window / of no stream
                      "new_streams": 0,  # a vehicle's stream replaced after resync_frames consistent frames
                      "oversize": 0,  # frames over max_frame_rows rows, or over 8 x max_tick_rows waiting
                      "vehicles": 0,  # streams open now
                      # sharding (roadstream.fleet.ingest.shard):
                      "foreign_frames": 0,  # frames of vehicles outside this shard, dropped before decoding
                      "foreign_vehicles": 0,  # such vehicles seen in the last claim_grace_s (now)
                      "foreign_claimed": 0,  # of them, those seen claimed by another fleet-ingest (once each)
                      "unclaimed": 0,  # ... that NO fleet-ingest claimed within claim_grace_s: not estimated
                      "overlap": 0,  # vehicles also claimed by another fleet-ingest: estimates sent twice
                      "overlap_now": 0,  # of them, still both claimed now
                      "instances": 0}  # live fleet-ingest processes with this out_name (this one included)
        self.timers = {"receive": 0.0, "decode": 0.0, "tick": 0.0, "kernels": 0.0, "encode_publish": 0.0,
                       "collect": 0.0}
        self.tick_durations: deque[float] = deque(maxlen=100_000)
        self.errors: deque[str] = deque(maxlen=100)
        self._lock = threading.Lock()
        self._tick_lock = threading.Lock()
        self._queue: deque[tuple[str, bytes]] = deque()  # (vehicle, payload) in arrival order
        self._carry: list[tuple[str, bytes]] = []  # frames of a vehicle whose stream ends this tick: next's
        self._later: dict[str, list[Any]] = {}  # frames over max_tick_rows: the next tick's (None: the end)
        self._vid_of: dict[str, tuple[str, bool]] = {}  # key -> (vehicle, in this shard)
        self._own: dict[str, bool] = {}  # vehicle -> whether this process estimates it (on_frame)
        self._foreign_tick: dict[str, None] = {}  # foreign vehicles seen this tick
        self._foreign_seen: dict[str, float] = {}  # foreign vehicle -> the clock when last seen
        self._foreign_pending: dict[str, float] = {}  # foreign vehicle -> since when it is seen unclaimed
        self._foreign_verified: set[str] = set()
        self._foreign_flagged: set[str] = set()
        self._next_claim_check = -math.inf
        self._decoder = FrameDecoder()
        self._plans: dict[int, tuple[Any, Plan | None]] = {}
        self._encoder = EstimateEncoder(ESTIMATE_COLUMNS, "estimate")
        self._streams: dict[str, _Stream] = {}
        self._end_reason: dict[str, str] = {}
        self._next_idle_check = -math.inf
        self._log_budget = 20  # error lines logged per tick; the rest only counted (a flood must not log)
        self._suppressed = 0
        self._out_seq: dict[str, int] = {}
        self._pubs: dict[str, Any] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._subs: list[Any] = []

    # ---- input -----------------------------------------------------------------------------------
    def _error(self, msg: str) -> None:
        with self._lock:
            self.stats["errors"] += 1
            self.errors.append(msg)
            self._log_budget -= 1
            quiet = self._log_budget < 0
            if quiet:
                self._suppressed += 1
        if not quiet:
            log.error("fleet-ingest: %s", msg)

    def _route(self, key: str) -> str | None:
        """The vehicle of a sample's key, or None (counted) when it is another shard's: its payload is not
        even copied. (Selectors act in the subscription: Zenoh delivers only their keys.)"""
        hit = self._vid_of.get(key)
        if hit is None:
            parts = key.split("/")
            vid = parts[3] if len(parts) > 3 else "?"
            if len(self._vid_of) >= 4 * self.max_vehicles:  # bounded: fake ids must not grow it
                self._vid_of.clear()
            hit = self._vid_of[key] = (vid, self.filter.in_shard(vid))
        if hit[1]:
            return hit[0]
        self.stats["foreign_frames"] += 1
        self._foreign_tick[hit[0]] = None
        return None

    def _on_sample(self, sample: Any) -> None:
        t0 = time.thread_time()
        try:
            vid = self._route(str(sample.key_expr))
            if vid is not None:
                self._queue.append((vid, sample.payload.to_bytes()))
        except Exception as exc:  # noqa: BLE001 - never raise into Zenoh's thread
            self._error(f"failed on a frame: {exc}")
        self.timers["receive"] += time.thread_time() - t0

    def on_frame(self, vid: str, payload: bytes) -> None:
        """Queue one link frame of vehicle ``vid``; the next tick decodes it (the Zenoh callback calls this).

        With a shard or selectors, a frame of a vehicle this process does not estimate is dropped (counted
        in ``foreign_frames``)."""
        if self.filter.active:
            own = self._own.get(vid)
            if own is None:
                if len(self._own) >= 4 * self.max_vehicles:
                    self._own.clear()
                own = self._own[vid] = self.filter.selected(vid) and self.filter.in_shard(vid)
            if not own:
                self.stats["foreign_frames"] += 1
                self._foreign_tick[vid] = None
                return
        self._queue.append((vid, payload))

    def _drain(self) -> list[tuple[str, bytes]]:
        """Everything received so far, in arrival order (the FIFO channel first, then the queue)."""
        out: list[tuple[str, bytes]] = []
        if self.handler == "fifo":
            route = self._route
            for sub in self._subs:
                recv = sub.try_recv
                try:
                    while (s := recv()) is not None:
                        v = route(str(s.key_expr))
                        if v is not None:
                            out.append((v, s.payload.to_bytes()))
                except Exception as exc:  # noqa: BLE001 - e.g. the subscriber was undeclared meanwhile
                    if not self._stop.is_set():
                        self._error(f"failed to receive: {exc}")
        q = self._queue
        pop = q.popleft
        for _ in range(len(q)):
            out.append(pop())
        return out

    def _defer(self, vid: str, item: tuple[Any, bytes], rows: int) -> bool:
        """Keep a frame of a vehicle over max_tick_rows this tick for the next (False: too many waiting)."""
        q = self._later.setdefault(vid, [])
        if sum(it[0].port.rows for it in q if it is not None) + rows > 8 * self.max_tick_rows:
            if not q:
                del self._later[vid]
            return False
        q.append(item)
        return True

    def _idle(self, now: float) -> list[str]:
        """Vehicles without a frame for idle_timeout_s (for min(idle_timeout_s, 10 s) while all max_vehicles
        slots are taken: room for new vehicles): they are ended this tick (slots freed after it)."""
        full = len(self._streams) >= self.max_vehicles
        if now < self._next_idle_check and not full:
            return []
        self._next_idle_check = now + max(self.tick_s, min(1.0, self.idle_timeout_s / 4))
        limit = now - (min(self.idle_timeout_s, _PRESSURE_IDLE_S) if full else self.idle_timeout_s)
        out = [v for v, s in self._streams.items() if s.seen < limit and not s.ending]
        for v in out:
            self._streams[v].ending = True
            self._end_reason[v] = "idle_timeout"
        if out:
            self.stats["evicted"] += len(out)
            log.warning("fleet-ingest: %d vehicle(s) idle for %g s ended: %s", len(out), self.idle_timeout_s,
                        ", ".join(repr(v) for v in out[:5]) + (" ..." if len(out) > 5 else ""))
        return out

    def _sort(self, raw: list[tuple[str, bytes]], ending: Sequence[str] = ()
              ) -> tuple[dict[str, list], list[str]]:
        """Decode the frames' headers, check stream ids and sequence numbers: {vehicle: [(plan, payload),
        ...]}, ended (``ending``: vehicles ended anyway, e.g. idle).

        A vehicle's stream is its first frame's stream id and seq. A frame fits it when it has the same
        stream id and a seq from 64 below the next expected (a duplicate, dropped) to ``max_seq_jump``
        above it (frames were lost). A frame that does not fit is rejected (``seq_rejected``), and an end
        frame that does not fit is ignored (``eos_ignored``): one forged or garbled frame neither ends
        nor silences a vehicle. ``resync_frames`` consecutive non-fitting frames of one stream id and
        consecutive seqs are a new stream (a restarted sender): the old one ends this tick and those
        frames start the new one next tick (``new_streams``).
        """
        read, plans = self._decoder.read, self._plans
        streams, st = self._streams, self.stats
        now = self.clock()
        max_rows, max_tick = self.max_frame_rows, self.max_tick_rows
        per: dict[str, list] = {v: [] for v in ending}
        ended: dict[str, None] = dict.fromkeys(ending)
        tick = self.stats["ticks"]
        frames = refused = 0
        samples = self._take_later(per, ended, tick)
        later = self._later
        for vid, payload in raw:
            try:
                seq, sid, lay, data = read(payload)
            except Exception as exc:  # noqa: BLE001 - whatever the bytes, only this frame is lost
                self._bad_frame(vid, exc)
                continue
            s = streams.get(vid)
            if s is None:
                s = self._new_stream(vid, seq, sid, lay, now)
                if s is None:
                    refused += not lay.eos
                    continue
            elif s.ending:  # its stream ends this tick: the frame belongs to the next one
                self._carry.append((vid, payload))
                continue
            if seq == s.next and sid == s.stream:  # the usual case
                s.next = seq + 1
                s.seen = now
                if s.cand is not None:
                    s.cand = None
            elif not self._off_seq(vid, s, seq, sid, lay, payload, per, ended, now):
                continue
            frames += 1
            fr = per.get(vid)
            if fr is None:
                fr = per[vid] = []
            if lay.eos:
                self._end_frame(vid, s, ended)
                continue
            hit = plans.get(id(lay))
            pl = hit[1] if hit is not None and hit[0] is lay else self._plan_of(lay)
            if pl is not None and pl.port.rows:
                r = pl.port.rows
                if s.tick != tick:
                    s.tick, s.rows = tick, 0
                if r > max_rows or vid in later or s.rows + r > max_tick:
                    self._over(vid, seq, pl, data, r)
                    continue
                s.rows += r
                fr.append((pl, data))
                samples += r
        if refused:
            st["refused"] += refused
            self._error(f"{refused} frame(s) of new vehicles refused: {len(streams)} streams open "
                        f"(max_vehicles {self.max_vehicles}) or a vehicle id over 128 characters")
        st["frames"] += frames
        st["samples_in"] += samples
        # the old order of the ended list: first arrival in the tick
        return per, [v for v in per if v in ended]

    def _end_frame(self, vid: str, s: _Stream, ended: dict[str, None]) -> None:
        """The stream's own end frame: it ends this tick, or after its deferred frames."""
        if vid in self._later:
            self._later[vid].append(None)
        else:
            ended[vid] = None
            s.ending = True

    def _plan_of(self, lay: Any) -> Plan | None:
        """The layout's plan, made and cached (bounded) on its first sight."""
        if len(self._plans) > 8192:
            self._plans.clear()
        pl = plan(lay, self.port)
        self._plans[id(lay)] = (lay, pl)
        return pl

    def _over(self, vid: str, seq: int, pl: Plan, data: bytes, r: int) -> None:
        """A frame beyond the vehicle's max_tick_rows this tick waits for the next ticks (up to 8 x), one over
        max_frame_rows or beyond that is dropped (``oversize``)."""
        max_rows, max_tick = self.max_frame_rows, self.max_tick_rows
        if r <= max_rows and self._defer(vid, (pl, data), r):
            return
        self.stats["oversize"] += 1
        self._error(f"vehicle {vid!r}: frame {seq} dropped: {r} rows (limits: {max_rows} a frame, "
                    f"{max_tick} a vehicle a tick and {8 * max_tick} waiting)")

    def _take_later(self, per: dict[str, list], ended: dict[str, None], tick: int) -> int:
        """Frames deferred last tick (over max_tick_rows) go first, in order; the samples taken."""
        later, self._later = self._later, {}
        samples = 0
        for vid, items in later.items():
            s = self._streams.get(vid)
            if s is None or s.ending:
                continue
            fr = per.setdefault(vid, [])
            s.tick, s.rows = tick, 0
            for k, it in enumerate(items):
                if it is None:  # its end frame
                    ended[vid] = None
                    s.ending = True
                    break
                r = it[0].port.rows
                if s.rows + r > self.max_tick_rows:
                    self._later[vid] = items[k:]
                    break
                s.rows += r
                fr.append(it)
                samples += r
        return samples

    def _bad_frame(self, vid: str, exc: Exception) -> None:
        from roadstream.io.zenoh_codec import FrameError

        self.stats["bad_frames"] += 1
        what = str(exc) if isinstance(exc, FrameError) else f"{type(exc).__name__}: {exc}"
        self._error(f"vehicle {vid!r}: frame dropped, does not decode: {what}")

    def _new_stream(self, vid: str, seq: int, sid: str, lay: Any, now: float) -> _Stream | None:
        """The stream a vehicle's first frame opens; None for an end frame (ignored, counted) or when refused
        (max_vehicles streams open, or an id over 128 characters: the caller counts it)."""
        if lay.eos:  # nothing to end
            self.stats["eos_ignored"] += 1
            return None
        if len(self._streams) >= self.max_vehicles or len(vid) > 128:
            return None
        s = self._streams[vid] = _Stream(seq, sid, now)
        if self.registry is not None:
            self.registry.claim(vid)  # queued: a worker declares the liveliness token
        return s

    def _off_seq(self, vid: str, s: _Stream, seq: int, sid: str, lay: Any, payload: bytes,
                 per: dict[str, list], ended: dict[str, None], now: float) -> bool:
        """A frame not the next expected: True to take it (frames were lost before it), False when it is a
        duplicate (dropped, counted) or does not fit the stream (:meth:`_misfit`)."""
        nxt = s.next
        if sid == s.stream and nxt - _DUP_WINDOW <= seq <= nxt + self.max_seq_jump:
            s.seen = now
            s.cand = None
            if seq < nxt:
                self.stats["duplicates"] += 1
                return False
            if seq > nxt:
                self.stats["lost"] += seq - nxt
                log.warning("fleet-ingest: vehicle %r: %d frame(s) lost (expected %d, got %d)", vid,
                            seq - nxt, nxt, seq)
            s.next = seq + 1
            return True
        self._misfit(vid, s, seq, sid, lay, payload, per, ended)
        return False

    def _misfit(self, vid: str, s: _Stream, seq: int, sid: str, lay: Any, payload: bytes,
                per: dict[str, list], ended: dict[str, None]) -> None:
        """A frame that does not fit its vehicle's stream: ignored (an end frame) or rejected, and the
        resync_frames-th consecutive one of another stream starts that stream (the old one ends now)."""
        st, nxt, window = self.stats, s.next, self.max_seq_jump
        if lay.eos:
            st["eos_ignored"] += 1
            self._error(f"vehicle {vid!r}: end frame ignored: stream {sid!r} seq {seq} does not fit its "
                        f"stream {s.stream!r} (next seq {nxt}, window {window})")
            return
        st["seq_rejected"] += 1
        c = s.cand
        if c is not None and sid == s.cand_stream and seq == s.cand_next:
            c.append((vid, payload))
        else:
            c = s.cand = [(vid, payload)]
            s.cand_stream = sid
            self._error(f"vehicle {vid!r}: frame rejected: stream {sid!r} seq {seq} does not fit its "
                        f"stream {s.stream!r} (next seq {nxt}, window {window})")
        s.cand_next = seq + 1
        if len(c) >= self.resync_frames:  # a new stream: end the old one now, start it next tick
            st["new_streams"] += 1
            log.warning("fleet-ingest: vehicle %r: new stream %r from seq %d (was %r at %d)", vid, sid,
                        seq + 1 - len(c), s.stream, nxt)
            s.ending, s.cand = True, None
            self._end_reason[vid] = "new_stream"
            ended[vid] = None
            per.setdefault(vid, [])
            self._carry.extend(c)

    def _collect(self, per: dict[str, list]) -> tuple[list[str], np.ndarray, dict[str, np.ndarray]]:
        """The tick's input tables (:func:`.tables.collect_tables`)."""
        return collect_tables(self.estimator, per, self._slow_batch)

    def _slow_batch(self, vid: str, fr: list) -> Batch | None:
        """A vehicle's batch of this tick the general way (frames of differing layouts, odd columns); None
        (reported) when it cannot be estimated."""
        try:
            batches = [pl.port.batch(d) for pl, d in fr]
            b = batches[0] if len(batches) == 1 else concat_any(batches)
            self.estimator.check(vid, b)
        except (IngestError, ValueError) as exc:
            self._error(f"{exc}; the frame(s) of this tick are dropped")
            return None
        return b

    # ---- ticks -----------------------------------------------------------------------------------
    def tick(self) -> FleetOutput:
        """Run one tick now: estimate every vehicle with pending samples, publish the estimates."""
        with self._tick_lock:
            return self._tick()

    def _tick(self) -> FleetOutput:
        t0 = time.thread_time()
        self._log_budget, self._suppressed = 20, 0
        raw = self._drain()
        if self._carry:  # frames of streams that started while the old one ended, last tick
            raw[:0], self._carry = self._carry, []
        t1 = time.thread_time()
        per, ended = self._sort(raw, self._idle(self.clock()))
        self.stats["max_backlog"] = max(self.stats["max_backlog"], sum(len(f) for f in per.values()))
        t2 = time.thread_time()
        vehicles, cnt, tab = self._collect(per)
        t3 = time.thread_time()
        out = self.estimator.step_tables(vehicles, cnt, tab, end=ended)
        t4 = time.thread_time()
        self._publish(out, ended)
        t5 = time.thread_time()
        tm = self.timers
        tm["receive"] += t1 - t0
        tm["decode"] += t2 - t1
        tm["collect"] += t3 - t2
        tm["kernels"] += t4 - t3
        tm["encode_publish"] += t5 - t4
        tm["tick"] += t5 - t0
        self.tick_durations.append(t5 - t0)
        self.stats["ticks"] += 1
        self.stats["ended"] += len(ended)
        if ended:  # their slots and per-vehicle state are freed (a later frame starts a new stream)
            self.estimator.remove(ended)
            for v in ended:
                self._streams.pop(v, None)
                self._later.pop(v, None)
                self._out_seq.pop(v, None)
                self._pubs.pop(v, None)
                self._end_reason.pop(v, None)
                if self.registry is not None:
                    self.registry.release(v)
        self.stats["vehicles"] = len(self._streams)
        if self._foreign_tick or self.registry is not None:
            self._check_claims(self.clock())
        if self._suppressed:
            log.error("fleet-ingest: %d more error(s) this tick, not logged (counted in stats)",
                      self._suppressed)
        return out

    def _loop(self) -> None:
        nxt = time.monotonic() + self.tick_s
        while not self._stop.is_set():
            now = time.monotonic()
            if now < nxt:
                self._stop.wait(nxt - now)
                if self._stop.is_set():
                    break
            elif now - nxt > self.tick_s:
                self.stats["late_ticks"] += 1
            try:
                self.tick()
            except Exception as exc:
                self._error(f"tick failed: {type(exc).__name__}: {exc}")
                log.exception("fleet-ingest: tick failed")
            nxt = max(nxt + self.tick_s, time.monotonic() - self.tick_s)

    def warmup(self) -> None:
        """Load the compiled kernels (numba cache) before the first tick, on a throwaway estimator."""
        t = np.arange(12, dtype=np.int64) * 10_000_000
        b = Batch(t, {"acc_sprung": np.zeros(12), "acc_unsprung": np.zeros(12), "speed": np.full(12, 10.0)})
        e = FleetEstimator(self.estimator.params, capacity=2)
        e.step({"a": b, "b": b.slice(0, 5)})
        e.end(["a", "b"])

    def start(self) -> FleetIngestService:
        self.warmup()
        if self.handler == "fifo":
            import zenoh

            self._subs = [self.session.declare_subscriber(k, zenoh.handlers.FifoChannel(self.fifo_capacity))
                          for k in self.keys]
        else:
            self._subs = [self.session.declare_subscriber(k, self._on_sample) for k in self.keys]
        if self.claims and hasattr(self.session, "liveliness"):  # after the subscribers: a peer that sees
            # this instance's token has its subscriptions too
            self.registry = ShardRegistry(self.session, self.out_name, self.filter.spec_chunk(),
                                          clock=self.clock, max_ids=8 * self.max_vehicles,
                                          on_change=self._coverage_changed).start()
        self._thread = threading.Thread(target=self._loop, name="fleet-ingest-tick", daemon=True)
        self._thread.start()
        return self

    def stop(self, final_tick: bool = True) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            self._thread = None
        if self._subs:
            try:
                if self.handler == "fifo":  # keep what the channel holds for the final tick
                    with self._tick_lock:
                        self._queue.extend(self._drain())
                for sub in self._subs:
                    sub.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closed
                pass
            self._subs = []
        if final_tick:
            try:
                self.tick()
            except Exception as exc:  # noqa: BLE001
                self._error(f"final tick failed: {exc}")
        self._pubs.clear()
        for pub in self._declared:
            try:
                pub.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._declared.clear()
        if self.registry is not None:  # after the final tick: its end frames are out; then the claims go
            self.stats["overlap"] = self.registry.stats["overlap"]
            self.registry.stop()

    def report(self) -> dict[str, Any]:
        d = np.array(self.tick_durations) if self.tick_durations else np.zeros(1)
        return {"stats": dict(self.stats), "timers": {**self.timers, **self.estimator.timers},
                "vehicles": self.estimator.live, "fits": self.estimator.fits,
                "tick_p50_s": float(np.percentile(d, 50)), "tick_p99_s": float(np.percentile(d, 99)),
                "tick_max_s": float(d.max()), "shards": self.shard_status()}
