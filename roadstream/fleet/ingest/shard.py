"""Splitting a fleet between ``fleet-ingest`` processes: which process estimates which vehicle.

Two ways, combinable (docs/FLEET_INGEST.md, "Sharding"):

* **hash shards** (``--shard I/N``): vehicle ``v`` belongs to shard ``(h(v) * N) >> 64``, ``h`` the first
  8 bytes (big-endian) of BLAKE2b of the id's UTF-8 bytes, personalised ``roadstream-shard``
  (:func:`vehicle_hash`). Not Python's ``hash()``: that is salted per process, so two processes would
  disagree. Shard ``I`` of ``N`` owns the contiguous range ``[ceil(I 2^64 / N), ceil((I + 1) 2^64 / N))``
  of the hash space (:meth:`ShardSpec.bounds`), so the shards of one N partition it exactly, and the
  coverage of any set of live shards, even of different N, is computed exactly (:func:`coverage`).
  Every shard subscribes to all vehicles' link frames and drops the others' frames by their key,
  before their payload is copied or decoded: the vehicle key layout stays as it is.
* **selectors** (``--vehicles EXPR``): a Zenoh key expression over the vehicle ids, e.g.
  ``roadstream/@v1/vehicle/fleet-a-$*/**`` (``fleet-a-*`` is accepted and means the same), for
  operators who split by fleet: the shard subscribes to those keys only, so Zenoh does not even send
  it the other vehicles' frames (:func:`vehicle_selector`).

**Claims** (:class:`ShardRegistry`): every ``fleet-ingest`` declares a Zenoh liveliness token for
itself (``roadstream/@v1/fleet-ingest/<out>/instance/<zid>/<spec>``) and one per vehicle it
estimates (``roadstream/@v1/fleet-ingest/<out>/claim/<vehicle>/<zid>``, declared when the vehicle's
stream starts, undeclared when it ends), and watches everyone's. A vehicle claimed by two instances
at once is an *overlap* (its estimates are published twice; counted and logged by both); a
vehicle whose frames a hash shard drops as another shard's but that no instance claims within
``claim_grace_s`` is *unclaimed* (nobody publishes its estimates: a shard is missing, dead, full, or
configured with another N). The tokens are cheap (a declaration per vehicle, not per frame) and go
away by themselves when a process dies.
"""

from __future__ import annotations

import hashlib
import logging
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

log = logging.getLogger("roadstream.fleet.ingest")

KEY_PREFIX = "roadstream/@v1/vehicle"
REGISTRY_PREFIX = "roadstream/@v1/fleet-ingest"
HASH_SPACE = 1 << 64
MAX_SHARDS = 4096  # more processes than this for one fleet is a typo, not a deployment
_PERSON = b"roadstream-shard"  # BLAKE2b personalisation: this hash is for sharding, nothing else
_SHARD_RE = re.compile(r"([0-9]{1,6})/([0-9]{1,6})")
_CHUNK_BAD = re.compile(r"[/*$?#\s]")  # what a concrete vehicle id (one key chunk) cannot contain
MAX_SELECTOR_CHARS = 256


# ---- the hash ------------------------------------------------------------------------------------
def vehicle_hash(vehicle_id: str) -> int:
    """The vehicle's 64-bit shard hash: stable across processes, machines and Python versions.

    >>> vehicle_hash("car1") == vehicle_hash("car1") and vehicle_hash("car1") != vehicle_hash("car2")
    True
    """
    d = hashlib.blake2b(vehicle_id.encode("utf-8", "surrogatepass"), digest_size=8, person=_PERSON).digest()
    return int.from_bytes(d, "big")


def shard_of(vehicle_id: str, count: int) -> int:
    """The shard (0 .. count - 1) that estimates this vehicle when the fleet is split ``count`` ways."""
    return (vehicle_hash(vehicle_id) * count) >> 64


@dataclass(frozen=True)
class ShardSpec:
    """Shard ``index`` of ``count`` (``--shard I/N``)."""

    index: int
    count: int

    def __post_init__(self) -> None:
        if not (isinstance(self.count, int) and 1 <= self.count <= MAX_SHARDS):
            raise ValueError(f"--shard: N = {self.count!r} must be an integer from 1 to {MAX_SHARDS}")
        if not (isinstance(self.index, int) and 0 <= self.index < self.count):
            raise ValueError(f"--shard: I = {self.index!r} must be an integer with 0 <= I < N = {self.count}")

    @classmethod
    def parse(cls, text: str) -> ShardSpec:
        """``"I/N"`` with 0 <= I < N <= MAX_SHARDS; ValueError naming the value otherwise.

        >>> ShardSpec.parse("1/4")
        ShardSpec(index=1, count=4)
        """
        m = _SHARD_RE.fullmatch(text) if isinstance(text, str) else None
        if m is None:
            raise ValueError(f"--shard {text!r}: expected I/N with integers 0 <= I < N (e.g. 0/2 and 1/2)")
        i, n = int(m.group(1)), int(m.group(2))
        if not 1 <= n <= MAX_SHARDS:
            raise ValueError(f"--shard {text!r}: N = {n} must be from 1 to {MAX_SHARDS}")
        if not i < n:
            raise ValueError(f"--shard {text!r}: I = {i} must be below N = {n} (shards are numbered 0 .. "
                             f"{n - 1})")
        return cls(i, n)

    def owns(self, vehicle_id: str) -> bool:
        return (vehicle_hash(vehicle_id) * self.count) >> 64 == self.index

    def bounds(self) -> tuple[int, int]:
        """[lo, hi) of the hash space this shard owns (h * N >> 64 == I  <=>  lo <= h < hi)."""
        return -(-self.index * HASH_SPACE // self.count), -(-(self.index + 1) * HASH_SPACE // self.count)

    def chunk(self) -> str:
        """The spec as a key chunk (``1-of-4``)."""
        return f"{self.index}-of-{self.count}"

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"


def coverage(specs: Iterable[ShardSpec | None]) -> tuple[float, float]:
    """(uncovered, overlapped): the fractions of the hash space that no / more than one spec owns
    (``None``: an instance that takes every vehicle).

    >>> coverage([ShardSpec(0, 2), ShardSpec(1, 2)])
    (0.0, 0.0)
    >>> coverage([ShardSpec(0, 2), ShardSpec(0, 3)])
    (0.5, 0.3333333333333333)
    """
    events: dict[int, int] = {}
    for s in specs:
        lo, hi = (0, HASH_SPACE) if s is None else s.bounds()
        events[lo] = events.get(lo, 0) + 1
        events[hi] = events.get(hi, 0) - 1
    uncovered = overlapped = 0
    depth, pos = 0, 0
    for x in sorted(events) + [HASH_SPACE]:
        if x > pos:
            if depth == 0:
                uncovered += x - pos
            elif depth > 1:
                overlapped += x - pos
            pos = x
        depth += events.get(x, 0) if x < HASH_SPACE else 0
    return uncovered / HASH_SPACE, overlapped / HASH_SPACE


# ---- key-expression selectors --------------------------------------------------------------------
def _zenoh_reason(exc: BaseException) -> str:
    return str(exc).split(" at /", 1)[0]  # zenoh appends the Rust source location


def vehicle_selector(expr: str, link: str) -> str:
    """The link-frame subscription for an operator's ``--vehicles`` selector (ValueError when invalid).

    Accepted: ``roadstream/@v1/vehicle/<ids>/**``, ``roadstream/@v1/vehicle/<ids>/link/<link>``,
    ``roadstream/@v1/vehicle/<ids>`` or ``<ids>`` alone, where ``<ids>`` is ONE key chunk: a vehicle
    id, ``*`` (every vehicle), or a pattern with ``$*`` (any characters). A ``*`` inside a chunk (the
    glob ``fleet-a-*``) is read as ``$*``.

    >>> vehicle_selector("roadstream/@v1/vehicle/fleet-a-*/**", "main")
    'roadstream/@v1/vehicle/fleet-a-$*/link/main'
    """
    import zenoh

    if not isinstance(expr, str) or not expr or len(expr) > MAX_SELECTOR_CHARS:
        raise ValueError(f"--vehicles {str(expr)[:80]!r}: expected a key expression of 1 to "
                         f"{MAX_SELECTOR_CHARS} characters")
    rest = expr
    if expr.startswith(KEY_PREFIX + "/"):
        rest = expr[len(KEY_PREFIX) + 1:]
    elif "/" in expr:
        raise ValueError(f"--vehicles {expr!r}: must start with {KEY_PREFIX}/ (or be an id pattern alone, "
                         "e.g. 'fleet-a-*')")
    if rest in ("**", "*/**"):
        rest = "*"
    ids, _, tail = rest.partition("/")
    if tail not in ("", "**", f"link/{link}"):
        raise ValueError(f"--vehicles {expr!r}: after the vehicle id only '/**' or '/link/{link}' may follow "
                         f"(the selector picks vehicles; --link {link!r} picks their link), got '/{tail}'")
    if not ids or ids == "**":
        raise ValueError(f"--vehicles {expr!r}: the vehicle id chunk is empty or '**' (use '*' for every "
                         "vehicle)")
    if ids != "*":
        ids = re.sub(r"(?<!\$)\*", "$*", ids)  # glob 'fleet-a-*' -> Zenoh's 'fleet-a-$*'
    key = f"{KEY_PREFIX}/{ids}/link/{link}"
    try:
        ke = zenoh.KeyExpr(key)
    except Exception as exc:  # noqa: BLE001 - zenoh.ZError
        raise ValueError(f"--vehicles {expr!r}: not a valid Zenoh key expression ({key}): "
                         f"{_zenoh_reason(exc)}") from None
    if str(ke) != key:
        raise ValueError(f"--vehicles {expr!r}: not in canonical form (Zenoh reads it as {str(ke)!r})")
    return key


def check_disjoint(keys: list[str]) -> None:
    """ValueError when two selectors of one process intersect (their vehicles' frames would come twice)."""
    import zenoh

    kes = [zenoh.KeyExpr(k) for k in keys]
    for i in range(len(kes)):
        for j in range(i + 1, len(kes)):
            if kes[i].intersects(kes[j]):
                raise ValueError(f"--vehicles: {keys[i]!r} and {keys[j]!r} overlap (a vehicle matching both "
                                 "would be received twice); give disjoint selectors")


class VehicleFilter:
    """Which vehicles this process estimates: its hash shard (if any) AND its selectors (if any)."""

    def __init__(self, shard: ShardSpec | None = None, selectors: tuple[str, ...] = ()) -> None:
        import zenoh

        self.shard = shard
        self.selectors = tuple(selectors)
        self._kes = [zenoh.KeyExpr(k) for k in self.selectors]
        self._link = self.selectors[0].rsplit("/", 1)[1] if self.selectors else ""

    @property
    def active(self) -> bool:
        return self.shard is not None or bool(self.selectors)

    def selected(self, vehicle_id: str) -> bool:
        """Whether the selectors take this id (frames given to the service directly, not by subscription)."""
        if not self._kes:
            return True
        if not vehicle_id or _CHUNK_BAD.search(vehicle_id) or len(vehicle_id) > 128:
            return False
        import zenoh

        try:
            ke = zenoh.KeyExpr(f"{KEY_PREFIX}/{vehicle_id}/link/{self._link}")
        except Exception:  # noqa: BLE001 - not a key chunk: no selector takes it
            return False
        return any(k.intersects(ke) for k in self._kes)

    def in_shard(self, vehicle_id: str) -> bool:
        return self.shard is None or self.shard.owns(vehicle_id)

    def spec_chunk(self) -> str:
        """The instance token's spec chunk: ``all``, ``I-of-N``, ``select`` or ``select-I-of-N``."""
        parts = (["select"] if self.selectors else []) + ([self.shard.chunk()] if self.shard else [])
        return "-".join(parts) or "all"


def parse_spec_chunk(chunk: str) -> tuple[bool, ShardSpec | None]:
    """(has selectors, shard) of an instance token's spec chunk; ValueError when it is none."""
    sel = chunk == "select" or chunk.startswith("select-")
    rest = chunk[len("select-"):] if chunk.startswith("select-") else ("" if sel else chunk)
    if rest in ("", "all") and (sel or chunk == "all"):
        return sel, None
    m = re.fullmatch(r"([0-9]{1,6})-of-([0-9]{1,6})", rest)
    if m is None:
        raise ValueError(f"spec chunk {chunk!r}")
    return sel, ShardSpec(int(m.group(1)), int(m.group(2)))


# ---- claims on Zenoh liveliness ------------------------------------------------------------------
class ShardRegistry:
    """This process's liveliness tokens (itself, the vehicles it estimates) and everyone else's.

    ``claim``/``release`` only queue: a worker thread declares and undeclares the tokens (~0.2 ms
    each), so the tick never waits for Zenoh. The liveliness callbacks (Zenoh's threads) update the
    other instances' claims. Memory is bounded: at most ``max_ids`` vehicles' claims are followed.
    """

    def __init__(self, session: Any, out_name: str, spec: str, *, clock: Callable[[], float] = time.monotonic,
                 max_ids: int = 40_000, on_change: Callable[[], None] | None = None) -> None:
        self.session = session
        self.zid = str(session.zid())
        self.out_name = out_name
        self.spec = spec
        self.clock = clock
        self.max_ids = max_ids
        self.on_change = on_change
        self.base = f"{REGISTRY_PREFIX}/{out_name}"
        self.stats = {"overlap": 0, "claims_dropped": 0, "bad_tokens": 0}
        self._lock = threading.Lock()
        self._mine: set[str] = set()  # vehicles this process claims (as queued)
        self._others: dict[str, set[str]] = {}  # vehicle -> zids of the other instances claiming it now
        self._seen: dict[str, float] = {}  # vehicle -> the last time another instance's claim was live
        self._overlapping: set[str] = set()
        self._instances: dict[str, str] = {}  # zid -> spec chunk (this one included)
        self._todo: deque[tuple[bool, str]] = deque()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._tokens: dict[str, Any] = {}
        self._handles: list[Any] = []
        self._thread: threading.Thread | None = None

    # -- lifecycle
    def start(self) -> ShardRegistry:
        lv = self.session.liveliness()
        b = self.base
        self._handles.append(lv.declare_subscriber(f"{b}/claim/*/*", self._on_claim, history=True))
        self._handles.append(lv.declare_subscriber(f"{b}/instance/*/*", self._on_instance, history=True))
        self._handles.append(lv.declare_token(f"{self.base}/instance/{self.zid}/{self.spec}"))
        with self._lock:
            self._instances[self.zid] = self.spec
        self._thread = threading.Thread(target=self._work, name="fleet-ingest-claims", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            self._thread = None
        for h in self._handles + list(self._tokens.values()):  # the subscribers first: no events while ending
            try:
                h.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closed
                pass
        self._tokens.clear()
        self._handles.clear()

    # -- this process's claims
    def claim(self, vid: str) -> None:
        with self._lock:
            self._mine.add(vid)
            if self._others.get(vid):
                self._overlap(vid)
        self._todo.append((True, vid))
        self._wake.set()

    def release(self, vid: str) -> None:
        with self._lock:
            self._mine.discard(vid)
            self._overlapping.discard(vid)
        self._todo.append((False, vid))
        self._wake.set()

    def pending(self) -> int:
        return len(self._todo)

    def _work(self) -> None:
        lv = self.session.liveliness()
        while not self._stop.is_set():
            self._wake.wait(0.5)
            self._wake.clear()
            while self._todo and not self._stop.is_set():
                add, vid = self._todo.popleft()
                try:
                    if add and vid not in self._tokens:
                        self._tokens[vid] = lv.declare_token(f"{self.base}/claim/{vid}/{self.zid}")
                    elif not add and vid in self._tokens:
                        self._tokens.pop(vid).undeclare()
                except Exception as exc:  # noqa: BLE001 - a bad id chunk, a closed session: only this claim
                    log.error("fleet-ingest: claim of vehicle %r %s failed: %s", vid,
                              "declaring" if add else "undeclaring", _zenoh_reason(exc))

    # -- everyone's claims
    def _overlap(self, vid: str) -> None:  # with the lock
        if vid not in self._overlapping:
            self._overlapping.add(vid)
            self.stats["overlap"] += 1
            log.error("fleet-ingest: vehicle %r is also estimated by fleet-ingest %s: its estimates on %s "
                      "are published twice (overlapping shards or selectors)", vid,
                      ", ".join(sorted(self._others.get(vid, ()))),
                      f"{KEY_PREFIX}/{vid}/estimate/{self.out_name}")

    def _on_claim(self, sample: Any) -> None:
        import zenoh

        try:
            parts = str(sample.key_expr).split("/")
            vid, zid = parts[-2], parts[-1]
            if zid == self.zid:
                return
            put = sample.kind == zenoh.SampleKind.PUT
            now = self.clock()
            with self._lock:
                zs = self._others.get(vid)
                if put:
                    if zs is None:
                        if len(self._others) >= self.max_ids:
                            self.stats["claims_dropped"] += 1
                            return
                        zs = self._others[vid] = set()
                    zs.add(zid)
                    if vid in self._mine:
                        self._overlap(vid)
                elif zs is not None:
                    zs.discard(zid)
                    if not zs:
                        del self._others[vid]
                        self._overlapping.discard(vid)
                if len(self._seen) >= self.max_ids and vid not in self._seen:
                    self._seen = {v: t for v, t in self._seen.items() if v in self._others}
                self._seen[vid] = now
        except Exception:  # noqa: BLE001 - never raise into Zenoh's thread
            self.stats["bad_tokens"] += 1

    def _on_instance(self, sample: Any) -> None:
        import zenoh

        try:
            parts = str(sample.key_expr).split("/")
            zid, spec = parts[-2], parts[-1]
            parse_spec_chunk(spec)
            with self._lock:
                if sample.kind == zenoh.SampleKind.PUT:
                    if len(self._instances) < MAX_SHARDS:
                        self._instances[zid] = spec
                else:
                    self._instances.pop(zid, None)
        except Exception:  # noqa: BLE001 - a token that is no instance of ours: ignored, counted
            self.stats["bad_tokens"] += 1
            return
        if self.on_change is not None and not self._stop.is_set():
            self.on_change()

    def claimed_by_others(self, vid: str, since: float) -> bool:
        """Whether another instance claims ``vid`` now or did at some time >= ``since``."""
        with self._lock:
            return bool(self._others.get(vid)) or self._seen.get(vid, -1e300) >= since

    def overlapping(self) -> int:
        with self._lock:
            return len(self._overlapping)

    def instances(self) -> dict[str, str]:
        with self._lock:
            return dict(self._instances)

    def coverage(self) -> dict[str, Any]:
        """The live instances and, when none of them uses a selector, the coverage of the hash space."""
        inst = self.instances()
        specs, selective = [], False
        for spec in inst.values():
            sel, sh = parse_spec_chunk(spec)
            selective = selective or sel
            specs.append(sh)
        out: dict[str, Any] = {"instances": len(inst), "specs": sorted(inst.values())}
        if selective:
            out["uncovered"] = out["overlapped"] = None  # selectors: not computable from the specs
        else:
            out["uncovered"], out["overlapped"] = coverage(specs)
        return out
