"""The fleet estimator: the NARX -> PASCKF -> arbiter chain over many vehicles at once (lane-batched kernels).

See :mod:`roadstream.fleet.ingest` for the design."""

from __future__ import annotations

import logging
import math
import time
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from roadstream.analysis.iso8608 import CLASS_LETTERS, GD_A
from roadstream.core.batch import Batch
from roadstream.kernels.align import aligned_counts, delay_column, delay_estimate, flush_column, held_init
from roadstream.kernels.arbiter import load_fusion_table
from roadstream.kernels.arbiter_rules import ArbiterLanes, arbiter_setup, arbiter_step
from roadstream.kernels.road_class import RoadClassLanes, road_class_lanes

log = logging.getLogger("roadstream.fleet.ingest")


REQUIRED = ("acc_sprung", "acc_unsprung", "speed")
OPTIONAL = ("gap", "distance", "latitude", "longitude")
_IN_COLS = (*REQUIRED, *OPTIONAL)
_NARX_NEW = ("narx_elevation", "narx_sigma", "narx_class", "narx_gq")
_PASCKF_NEW = ("pasckf_elevation", "pasckf_sigma", "eta", "converged", "gamma", "stroke_rate")
ESTIMATE_COLUMNS = ("elevation", "sigma", "source", "source_reason", "weight", "road_class", "narx_elevation",
                    "narx_sigma", "narx_gq", "pasckf_elevation", "pasckf_sigma", "eta", "converged", "gamma",
                    "stroke_rate", "speed", "distance", "latitude", "longitude")
_SCKF_FIELDS = ("x", "S", "t_ns", "started", "v_last", "nis_ema", "n_since_init", "n_reinit")


class IngestError(ValueError):
    """A vehicle's frame cannot be used; the message names the vehicle, the field and the value."""


def estimate_key(vehicle_id: str, name: str = "fleet") -> str:
    """``roadstream/@v1/vehicle/<id>/estimate/<name>``.

    >>> estimate_key("car7")
    'roadstream/@v1/vehicle/car7/estimate/fleet'
    """
    from roadstream.io.contract import zenoh_key

    return zenoh_key(vehicle_id, f"estimate/{name}")


def _narx_defaults() -> Any:
    from roadstream.stages.narx import NarxParams

    return NarxParams(estimator="narx", identify_s=0.0)


def _pasckf_defaults() -> Any:
    from roadstream.stages.pasckf import FilterParams

    return FilterParams(sigma_acc=0.001, identify_s=0.0, sigma_acc_auto=False)


def _arbiter_defaults() -> Any:
    from roadstream.stages.arbiter import ArbiterStageParams

    return ArbiterStageParams(mode="fusion")


@dataclass(frozen=True)
class FleetParams:
    """The chain's params: the narx, pasckf and arbiter stages' own Params classes (docs, bounds and
    defaults there), as config/split_cloud.yaml's stages take them, plus the fleet's batching.

    Defaults: narx with the network (estimator narx) and no identification, pasckf with the paper
    sensors (sigma_acc 0.001, fixed) and no identification, arbiter in fusion mode (paper mode works too).
    """

    narx: Any = field(default_factory=_narx_defaults)  # roadstream.stages.narx.NarxParams
    pasckf: Any = field(default_factory=_pasckf_defaults)  # roadstream.stages.pasckf.FilterParams
    arbiter: Any = field(default_factory=_arbiter_defaults)  # roadstream.stages.arbiter.ArbiterStageParams
    vehicle: Any = None  # VehicleParams of every vehicle; None: the defaults (Table 2)
    stagger_class_fits: bool = True  # each vehicle's class fits at its own phase (class_phase): no fit bursts
    block: int = 64  # SCKF lanes per block
    max_rows: int = 128  # a longer step is split into sub-steps of this many rows (same result)
    sigma_acc: float | None = None  # shorthand for pasckf.sigma_acc (the fleet-ingest CLI's --sigma-acc)

    def __post_init__(self) -> None:
        if self.sigma_acc is not None:
            from dataclasses import replace

            object.__setattr__(self, "pasckf", replace(self.pasckf, sigma_acc=float(self.sigma_acc)))
        n, f = self.narx, self.pasckf
        unsupported = [("narx.estimator", n.estimator, n.estimator != "narx"),
                       ("narx.identify_s", n.identify_s, n.identify_s > 0),
                       ("pasckf.identify_s", f.identify_s, f.identify_s > 0),
                       ("pasckf.lag", f.lag, f.lag != 0), ("pasckf.class_source", f.class_source,
                                                         f.class_source != "narx")]
        for name, value, bad in unsupported:
            if bad:
                raise ValueError(f"fleet params: {name} = {value!r} is not supported by fleet-ingest (it runs "
                                 "the network without identification, lag 0, the NARX class)")
        if f.bias not in ("highpass", "states", "none"):
            raise ValueError(f"fleet params: pasckf.bias {f.bias!r} unknown; known: highpass, states, none")
        if f.elevation not in ("integrated", "posterior"):
            raise ValueError(f"fleet params: pasckf.elevation {f.elevation!r} unknown; known: integrated, posterior")
        if self.arbiter.mode not in ("paper", "fusion"):
            raise ValueError(f"fleet params: arbiter.mode {self.arbiter.mode!r} unknown; known: paper, fusion")
        if self.max_rows < 1 or self.block < 1:
            raise ValueError(f"fleet params: max_rows {self.max_rows} and block {self.block} must be >= 1")


class _Delay:
    """The stages' row alignment (roadstream.kernels.align) over slots: per column a held store
    (slots, D, ...) right-aligned, ``h`` held rows per slot."""

    def __init__(self, delay: int, cap: int) -> None:
        self.D = int(delay)
        self.h = np.zeros(cap, np.int64)
        self.held: dict[str, np.ndarray] = {}

    def grow(self, cap: int) -> None:
        self.h = np.concatenate([self.h, np.zeros(cap - self.h.size, np.int64)])
        for k, v in self.held.items():
            self.held[k] = np.concatenate([v, np.zeros((cap - v.shape[0], *v.shape[1:]), v.dtype)], axis=0)

    def take(self, idx: np.ndarray) -> None:
        self.h = self.h[idx]
        self.held = {k: v[idx] for k, v in self.held.items()}

    def reset(self, i: int) -> None:
        self.h[i] = 0
        for v in self.held.values():
            v[i] = 0

    def _store(self, name: str, a: np.ndarray) -> np.ndarray:
        if name not in self.held:
            self.held[name] = held_init(self.h.size, self.D, a.shape[2:], a.dtype)
        return self.held[name]

    def merge(self, slots: np.ndarray, cols: Mapping[str, np.ndarray], cnt: np.ndarray,
              est: Mapping[str, np.ndarray]) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """(output table, counts): row k of est estimates row k - D of the stream."""
        if self.D == 0:
            return {**cols, **est}, cnt
        h = self.h[slots]
        out: dict[str, np.ndarray] = {}
        n_out, n_new = aligned_counts(h, cnt, self.D)
        for name, a in cols.items():
            store = self._store(name, a)
            out[name], _, store[slots], _ = delay_column(store[slots], h, a, cnt, self.D)
        for name, a in est.items():
            out[name] = delay_estimate(a, h, cnt, self.D)
        self.h[slots] = n_new
        return out, n_out

    def flush(self, slots: np.ndarray, nan_cols: Sequence[str]) -> tuple[dict[str, np.ndarray], np.ndarray]:
        h = self.h[slots].copy()
        out = {name: flush_column(store[slots], h) for name, store in self.held.items()}
        rows = int(h.max()) if h.size else 0
        for name in nan_cols:
            out[name] = np.full((rows, slots.size), np.nan)
        self.h[slots] = 0
        return out, h


@dataclass
class FleetOutput:
    """One step's estimates: ``cols[name]`` (rows, lanes), lane i = ``vehicles[i]`` with ``counts[i]`` rows."""

    vehicles: list[str]
    counts: np.ndarray
    cols: dict[str, np.ndarray]
    t_ns: np.ndarray

    def batch(self, i: int) -> Batch:
        n = int(self.counts[i])
        return Batch(self.t_ns[:n, i].copy(), {k: self.cols[k][:n, i].copy() for k in ESTIMATE_COLUMNS})

    def batches(self) -> dict[str, Batch]:
        return {v: self.batch(i) for i, v in enumerate(self.vehicles) if self.counts[i] > 0}

    @staticmethod
    def join(parts: Sequence[FleetOutput]) -> dict[str, Batch]:
        acc: dict[str, list[Batch]] = {}
        for p in parts:
            for v, b in p.batches().items():
                acc.setdefault(v, []).append(b)
        return {v: Batch.concat(bs) for v, bs in acc.items()}


class FleetEstimator:
    """NARX -> PASCKF -> arbiter (fusion) for many vehicles, state in slots, one kernel call per step.

    ``step({vehicle_id: Batch})`` takes each vehicle's new grid rows (columns REQUIRED, and
    OPTIONAL where present) and returns a :class:`FleetOutput` with the rows whose estimate is
    complete; ``end(vehicle_ids)`` flushes vehicles whose stream ended. Slots are assigned on
    first sight; ``slot_of`` maps ids to slots. Timings of the step's parts are accumulated in
    ``timers`` (seconds).
    """

    def __init__(self, params: FleetParams | None = None, capacity: int = 16) -> None:
        from roadstream.kernels.input_hp import input_sos
        from roadstream.kernels.narx import load_model
        from roadstream.kernels.pasckf import PasckfParams
        from roadstream.kernels.road_class import RoadClassParams
        from roadstream.kernels.road_model import class_gq
        from roadstream.kernels.sckf import SckfParams

        p = params or FleetParams()
        self.params = p
        pn, pf, pa = p.narx, p.pasckf, p.arbiter
        self.model = load_model(pn.model)
        self.rcp = RoadClassParams(window_s=pn.class_window_s,
                                   update_every=max(1, int(round(pn.class_update_s / 0.01))),
                                   initial_class=pn.initial_class)
        by_class = self.model.metadata.get("val_residual_std_by_class_m", {}) if isinstance(
            self.model.metadata, dict) else {}
        self.sigma_by_class = np.array([float(by_class.get(c, self.model.residual_std_m)) for c in CLASS_LETTERS])
        ref = (self.model.metadata.get("car_inputs") or {}).get("reference") if isinstance(
            self.model.metadata, dict) else None
        self.reference = None if ref is None else (float(ref["ms_mu"]), float(ref["kt_mu"]))
        v = p.vehicle
        # the car the network's inputs are mapped from (roadstream.stages.narx: the vehicle file, else the reference)
        self.car = (v.ms / v.mu, v.kt / v.mu) if v is not None else self.reference
        kw: dict[str, Any] = dict(sigma_acc=(pf.sigma_acc, pf.sigma_acc), gq_nominal=class_gq(pf.road_class),
                                  estimate_bias=pf.bias == "states", max_gap_s=pf.max_gap_s)
        if v is not None:
            kw["vehicle"] = v
        self.kp = PasckfParams(sckf=SckfParams(**kw))
        self.sos_in = input_sos(pf.bias, pf.highpass_hz)
        from scipy.signal import butter

        self.sos_el = butter(2, pf.elevation_hp_hz, btype="highpass", fs=100.0, output="sos")
        self.arb = arbiter_setup(pa, load_fusion_table(pa.fusion_model) if pa.mode == "fusion" else None)
        self.sigma_acc_rms = float(np.sqrt(np.mean(np.square(self.kp.sckf.sigma_acc))))
        self.W = self.rcp.window_samples
        self.R = self.W + p.max_rows  # ring length: a fit's window is never overwritten within a step
        self.slot_of: dict[str, int] = {}
        self.vehicles: list[str | None] = []  # by slot; None: a freed slot
        self._free: list[int] = []  # freed slots below len(vehicles) (a heap)
        self.cap = 0
        self._cap0 = max(1, capacity)
        self.timers = {"narx": 0.0, "road_class": 0.0, "pasckf": 0.0, "arbiter": 0.0, "assemble": 0.0}
        self.fits = 0
        self._alloc(max(1, capacity))

    # ---- state ---------------------------------------------------------------------------------
    def _alloc(self, cap: int) -> None:
        from roadstream.kernels.narx_batched import narx_batch_init
        from roadstream.kernels.sckf_batched import SckfBatchState, batch_init

        old = self.cap
        n = cap - old

        def ext(a: np.ndarray | None, fill: Any, shape: tuple[int, ...], dtype: Any) -> np.ndarray:
            new = np.full((n, *shape), fill, dtype)
            return new if a is None else np.concatenate([a, new], axis=0)

        g = getattr
        nb = narx_batch_init(self.model, n)
        if old == 0:
            self.narx = nb
            self.sckf = batch_init(self.kp.sckf, n)
            self.d_narx = _Delay(self.model.delay_samples, cap)
            self.d_pasckf = _Delay(self.params.pasckf.measurement_delay, cap)
        else:
            from roadstream.kernels.narx_batched import NarxBatchState

            self.narx = NarxBatchState(*(np.concatenate([g(self.narx, f), g(nb, f)]) for f in ("acc", "y", "n")))
            s0 = batch_init(self.kp.sckf, n)
            self.sckf = SckfBatchState(**{f: np.concatenate([g(self.sckf, f), g(s0, f)]) for f in _SCKF_FIELDS})
            self.d_narx.grow(cap)
            self.d_pasckf.grow(cap)
        s = self.__dict__
        for name, fill, shape, dtype in self._lane_specs():
            s[name] = ext(s.get(name), fill, shape, dtype)
        self.cap = cap

    def _lane_specs(self) -> tuple[tuple[str, Any, tuple[int, ...], Any], ...]:
        """(attribute, initial value, per-lane shape, dtype) of every per-slot array besides narx/sckf/delays."""
        nsec = 1 if self.sos_in is None else self.sos_in.shape[0]
        return (
            # road class (roadstream.kernels.road_class.RoadClassLanes, fields prefixed rc_)
            ("rc_y", 0.0, (self.R,), float), ("rc_ds", 0.0, (self.R,), float), ("rc_n", 0, (), np.int64),
            ("rc_class_index", -1, (), np.int64), ("rc_gd_fit", math.nan, (), float), ("rc_phase", 0, (), np.int64),
            ("hp_zi", 0.0, (2, nsec, 2), float),  # input high-pass (channel, section, 2)
            ("el_t", 0, (), np.int64), ("el_last", 0.0, (3,), float), ("el_started", False, (), bool),
            ("el_zi", 0.0, (self.sos_el.shape[0], 2), float),
            # arbiter (roadstream.kernels.arbiter_rules.ArbiterLanes, fields prefixed arb_)
            ("arb_t0_ns", -1, (), np.int64), ("arb_hp_zi", 0.0, (1, 2), float), ("arb_hp_started", False, (), bool),
            ("arb_hp_last", math.nan, (), float),
            ("arb_blend_zi", 0.0, (1, 2), float), ("arb_d_prev", math.nan, (), float),
            ("arb_last_class", -1, (), np.int64), ("arb_since_ns", 0, (), np.int64),
            ("last_t", np.iinfo(np.int64).min, (), np.int64),
        )

    def _all(self, slots: np.ndarray) -> bool:
        """Whether ``slots`` are all slots in order (then the kernels get the state arrays as they are)."""
        return slots.size == self.cap and bool(slots[0] == 0 and slots[-1] == self.cap - 1) and bool(
            (np.diff(slots) == 1).all())

    def _lanes(self, cls: Any, prefix: str, slots: np.ndarray) -> Any:
        """The kernel state ``cls`` (a dataclass of per-lane arrays) of these slots (the kernels never modify
        it: all slots in order are passed without a copy)."""
        s = self.__dict__
        if self._all(slots):
            return cls(*(s[prefix + f.name] for f in fields(cls)))
        return cls(*(s[prefix + f.name][slots] for f in fields(cls)))

    def _put(self, prefix: str, slots: np.ndarray, state: Any) -> None:
        s = self.__dict__
        every = self._all(slots)
        for f in fields(state):
            if every:
                s[prefix + f.name] = getattr(state, f.name)
            else:
                s[prefix + f.name][slots] = getattr(state, f.name)

    def _reset(self, i: int) -> None:
        """Slot i back to the state a new slot has (a freed slot given to another vehicle)."""
        from roadstream.kernels.narx_batched import narx_batch_init
        from roadstream.kernels.sckf_batched import batch_init

        nb = narx_batch_init(self.model, 1)
        for f in ("acc", "y", "n"):
            getattr(self.narx, f)[i] = getattr(nb, f)[0]
        s0 = batch_init(self.kp.sckf, 1)
        for f in _SCKF_FIELDS:
            getattr(self.sckf, f)[i] = getattr(s0, f)[0]
        for d in (self.d_narx, self.d_pasckf):
            d.reset(i)
        s = self.__dict__
        for name, fill, _, _ in self._lane_specs():
            s[name][i] = fill

    def _compact(self) -> None:
        """Move the live slots to the front and shrink the state to the next power of two (frees memory)."""
        from roadstream.kernels.narx_batched import NarxBatchState
        from roadstream.kernels.sckf_batched import SckfBatchState

        live = sorted(self.slot_of.values())
        idx = np.array(live, np.int64)
        self.narx = NarxBatchState(*(getattr(self.narx, f)[idx] for f in ("acc", "y", "n")))
        self.sckf = SckfBatchState(**{f: getattr(self.sckf, f)[idx] for f in _SCKF_FIELDS})
        for d in (self.d_narx, self.d_pasckf):
            d.take(idx)
        s = self.__dict__
        for name, *_ in self._lane_specs():
            s[name] = s[name][idx]
        names = [self.vehicles[i] for i in live]
        self.vehicles = list(names)
        self.slot_of = {v: k for k, v in enumerate(names)}  # type: ignore[misc]
        self._free = []
        self.cap = len(live)
        cap = self._cap0
        while cap < 2 * len(live):
            cap *= 2
        self._alloc(cap)

    def remove(self, vehicles: Sequence[str]) -> int:
        """Forget vehicles (their stream ended or they were evicted): their slots are freed for others, and
        the state shrinks when at most a quarter of it is in use. Returns how many were removed."""
        import heapq

        n = 0
        for v in vehicles:
            i = self.slot_of.pop(v, None)
            if i is None:
                continue
            self.vehicles[i] = None  # type: ignore[call-overload]
            self._reset(i)  # fresh for whichever vehicle gets it next
            heapq.heappush(self._free, i)
            n += 1
        while self.vehicles and self.vehicles[-1] is None:  # trailing free slots: back to the high-water mark
            self.vehicles.pop()
        self._free = [i for i in self._free if i < len(self.vehicles)]
        heapq.heapify(self._free)
        if self.cap > self._cap0 and 4 * len(self.slot_of) <= self.cap:
            self._compact()
        return n

    @property
    def live(self) -> int:
        """Vehicles holding a slot."""
        return len(self.slot_of)

    def state_nbytes(self) -> int:
        """Bytes of per-slot state (all slots, used or not)."""
        arrays = [getattr(self.narx, f) for f in ("acc", "y", "n")] + [getattr(self.sckf, f) for f in _SCKF_FIELDS]
        for d in (self.d_narx, self.d_pasckf):
            arrays += [d.h, *d.held.values()]
        arrays += [self.__dict__[name] for name, *_ in self._lane_specs()]
        return int(sum(a.nbytes for a in arrays))

    def slot(self, vehicle_id: str) -> int:
        """The vehicle's slot; a new vehicle gets the lowest free one, else the next (capacity doubles when full)."""
        i = self.slot_of.get(vehicle_id)
        if i is None:
            if self._free:
                import heapq

                i = heapq.heappop(self._free)
                self.vehicles[i] = vehicle_id
            else:
                i = len(self.vehicles)
                if i >= self.cap:
                    self._alloc(2 * self.cap)
                self.vehicles.append(vehicle_id)
            self.slot_of[vehicle_id] = i
            self.rc_phase[i] = class_phase(vehicle_id, self.rcp.update_every) if self.params.stagger_class_fits else 0
        return i

    # ---- the step ------------------------------------------------------------------------------
    def check(self, vehicle_id: str, batch: Batch) -> None:
        """Raise IngestError (naming vehicle, field, value) if the batch cannot be estimated."""
        for c in REQUIRED:
            if c not in batch:
                raise IngestError(f"vehicle {vehicle_id!r}: column {c!r} is missing; columns: {list(batch.columns)}")
        for c in _IN_COLS:
            if c in batch:
                a = batch[c]
                if a.ndim != 1 or a.dtype.kind not in "fiub":
                    raise IngestError(f"vehicle {vehicle_id!r}: column {c!r} has shape {a.shape} dtype {a.dtype}, "
                                      f"expected ({len(batch)},) numbers")
        t = batch.t_ns
        if t.size:
            d = np.diff(t)
            if d.size and d.min() <= 0:
                i = int(np.argmin(d))
                raise IngestError(f"vehicle {vehicle_id!r}: field 't_ns' = {int(t[i + 1])} does not increase "
                                  f"(after {int(t[i])})")
            i = self.slot_of.get(vehicle_id)
            if i is not None and t[0] <= self.last_t[i]:
                raise IngestError(f"vehicle {vehicle_id!r}: field 't_ns' = {int(t[0])} is not after the last "
                                  f"sample {int(self.last_t[i])}")

    def step(self, inputs: Mapping[str, Batch], end: Sequence[str] = ()) -> FleetOutput:
        """Estimate the new rows of every vehicle in ``inputs``; then flush the vehicles in ``end``."""
        items = [(v, b) for v, b in inputs.items() if len(b)]
        for v, b in items:
            self.check(v, b)
        t0 = time.thread_time()
        vids = [v for v, _ in items]
        cnt = np.array([len(b) for _, b in items], np.int64)
        A, N = len(items), int(cnt.max()) if items else 0
        tab: dict[str, np.ndarray] = {}
        if items:
            ii = np.concatenate([np.arange(c) for c in cnt])
            ll = np.repeat(np.arange(A), cnt)
            t = np.zeros((N, A), np.int64)
            t[ii, ll] = np.concatenate([b.t_ns for _, b in items])
            tab["t_ns"] = t
            for c in _IN_COLS:
                a = np.full((N, A), 0.0 if c == "gap" else np.nan)
                a[ii, ll] = np.concatenate([np.asarray(b[c], float) if c in b else
                                            np.full(len(b), 0.0 if c == "gap" else np.nan) for _, b in items])
                tab[c] = a
        self.timers["assemble"] += time.thread_time() - t0
        return self.step_tables(vids, cnt, tab, end=end)

    @staticmethod
    def empty_tables(rows: int, lanes: int) -> dict[str, np.ndarray]:
        """Input tables for :meth:`step_tables`: t_ns (rows, lanes) int64 0, the columns float64 NaN (gap 0)."""
        tab = {"t_ns": np.zeros((rows, lanes), np.int64)}
        for c in _IN_COLS:
            tab[c] = np.full((rows, lanes), 0.0 if c == "gap" else np.nan)
        return tab

    def check_tables(self, vehicles: Sequence[str], cnt: np.ndarray, tab: Mapping[str, np.ndarray]) -> np.ndarray:
        """Lanes whose times do not increase (within the lane or after the vehicle's last sample): a bool mask."""
        t = tab["t_ns"]
        N, A = t.shape
        bad = np.zeros(A, bool)
        if N == 0 or A == 0:
            return bad
        if N > 1:
            inside = np.arange(N - 1)[:, None] < (cnt - 1)[None, :]
            bad |= ((np.diff(t, axis=0) <= 0) & inside).any(axis=0)
        so = self.slot_of
        known = np.array([so.get(v, -1) for v in vehicles], np.int64)
        has = (known >= 0) & (cnt > 0)
        if has.any():
            bad[has] |= t[0, has] <= self.last_t[known[has]]
        return bad

    def step_tables(self, vehicles: Sequence[str], counts: np.ndarray, tables: Mapping[str, np.ndarray],
                    end: Sequence[str] = ()) -> FleetOutput:
        """:meth:`step` on ready tables: lane i = ``vehicles[i]`` (distinct) with ``counts[i]`` rows of
        ``tables`` (``t_ns`` and every input column as :meth:`empty_tables` makes them). Same result."""
        cnt = np.asarray(counts, np.int64)
        parts: list[FleetOutput] = []
        if len(vehicles):
            bad = self.check_tables(vehicles, cnt, tables)
            if bad.any():  # the message check() gives
                i = int(np.flatnonzero(bad)[0])
                n = int(cnt[i])
                self.check(vehicles[i], Batch(tables["t_ns"][:n, i], {c: tables[c][:n, i] for c in _IN_COLS}))
                raise IngestError(f"vehicle {vehicles[i]!r}: field 't_ns' does not increase")
            slots = np.array([self.slot(v) for v in vehicles], np.int64)
            # a step longer than max_rows runs as sub-steps (every kernel is chunk-invariant)
            M = self.params.max_rows
            off = 0
            while True:
                c = np.clip(cnt - off, 0, M)
                sel = np.flatnonzero(c > 0)
                if sel.size == 0:
                    break
                t0 = time.thread_time()
                n = int(c[sel].max())
                if off == 0 and n == tables["t_ns"].shape[0] and sel.size == cnt.size:
                    sub = dict(tables)
                else:
                    sub = {k: v[off:off + n][:, sel] for k, v in tables.items()}
                self.timers["assemble"] += time.thread_time() - t0
                parts.append(self._step(slots[sel], c[sel], sub))
                off += M
        if end:
            parts.append(self._flush([self.slot(v) for v in end if v in self.slot_of]))
        return _concat_outputs(parts)

    def end(self, vehicles: Sequence[str]) -> FleetOutput:
        """Flush vehicles whose stream ended (their held rows come out with NaN estimates)."""
        return self.step({}, end=vehicles)

    def _step(self, slots: np.ndarray, cnt: np.ndarray, cols: dict[str, np.ndarray]) -> FleetOutput:
        t = cols["t_ns"]
        self.last_t[slots] = t[cnt - 1, np.arange(slots.size)]
        est = self._narx(slots, cols, cnt)
        out1, c1 = self.d_narx.merge(slots, cols, cnt, est)
        return self._after_narx(slots, out1, c1, flush=False)

    def _flush(self, slots_l: list[int]) -> FleetOutput:
        slots = np.array(slots_l, np.int64)
        out1, c1 = self.d_narx.flush(slots, _NARX_NEW)
        return self._after_narx(slots, out1, c1, flush=True)

    def _after_narx(self, slots: np.ndarray, out1: dict[str, np.ndarray], c1: np.ndarray,
                    flush: bool) -> FleetOutput:
        est2 = self._pasckf(slots, out1, c1)
        out2, c2 = self.d_pasckf.merge(slots, out1, c1, est2)
        res = [self._arbiter(slots, out2, c2)]
        if flush:
            out3, c3 = self.d_pasckf.flush(slots, _PASCKF_NEW)
            res.append(self._arbiter(slots, out3, c3))
        return _concat_outputs(res)

    # ---- NARX and the road class -----------------------------------------------------------------
    def _narx(self, slots: np.ndarray, cols: dict[str, np.ndarray], cnt: np.ndarray) -> dict[str, np.ndarray]:
        from roadstream.kernels.narx import car_inputs
        from roadstream.kernels.narx_batched import narx_run_batched

        t0 = time.thread_time()
        a_s, a_u = cols["acc_sprung"], cols["acc_unsprung"]
        net_in = a_s if self.reference is None else car_inputs(a_s, a_u, self.car, self.reference)
        st, y = narx_run_batched(self.model, self.narx.take(slots), net_in, a_u, cnt, cols["gap"])
        self.narx.acc[slots], self.narx.y[slots], self.narx.n[slots] = st.acc, st.y, st.n
        t1 = time.thread_time()
        self.timers["narx"] += t1 - t0
        ci = self._road_class(slots, y, cols["speed"], cnt)
        gq = GD_A * 4.0 ** ci.astype(float)
        self.timers["road_class"] += time.thread_time() - t1
        return {"narx_elevation": y, "narx_sigma": self.sigma_by_class[ci], "narx_class": ci.astype(float),
                "narx_gq": gq}

    def _road_class(self, slots: np.ndarray, y: np.ndarray, v: np.ndarray, cnt: np.ndarray) -> np.ndarray:
        """The class per (row, lane): roadstream.kernels.road_class.road_class_lanes over the slots."""
        # the ring is this estimator's own state (or a copy of its slots): written in place, not copied again
        new, cls, fits = road_class_lanes(self.rcp, self._lanes(RoadClassLanes, "rc_", slots), y, v, cnt,
                                          inplace=True)
        self._put("rc_", slots, new)
        self.fits += fits
        return cls

    # ---- PASCKF ------------------------------------------------------------------------------------
    def _pasckf(self, slots: np.ndarray, cols: dict[str, np.ndarray], cnt: np.ndarray) -> dict[str, np.ndarray]:
        from roadstream.kernels.elevation_batched import integrated_elevation_lanes
        from roadstream.kernels.input_hp import input_highpass_step
        from roadstream.kernels.pasckf import eta_of
        from roadstream.kernels.sckf import FLAG_CONVERGED, FLAG_REINIT, FLAG_UPDATED
        from roadstream.kernels.sckf_batched import SckfBatchState, sckf_run_batched

        t0 = time.thread_time()
        N, A = cols["acc_sprung"].shape
        res = {k: np.full((N, A), np.nan) for k in _PASCKF_NEW}
        sub = np.flatnonzero(cnt > 0)
        if sub.size == 0 or N == 0:
            self.timers["pasckf"] += time.thread_time() - t0
            return res
        ss, c = slots[sub], cnt[sub]
        n = int(c.max())
        z = np.stack([cols["acc_sprung"][:n, sub], cols["acc_unsprung"][:n, sub]], axis=2)  # (n, A', 2)
        pad = np.arange(n)[:, None] >= c[None, :]
        z, self.hp_zi[ss] = input_highpass_step(self.sos_in, self.hp_zi[ss], z, c)
        nom = self.kp.sckf.gq_nominal
        gamma = cols["narx_gq"][:n, sub] / nom
        gamma = np.where(np.isfinite(gamma) & (gamma > 0), gamma, 1.0)
        gq = gamma * nom
        last = cols["t_ns"][c - 1, np.arange(sub.size)]
        t = np.where(pad, last[None, :], cols["t_ns"][:n, sub])
        zk = np.where(pad[:, :, None], np.nan, z)
        speed = np.where(pad, np.nan, cols["speed"][:n, sub])
        st0 = SckfBatchState(*(getattr(self.sckf, f)[ss] for f in (
            "x", "S", "t_ns", "started", "v_last", "nis_ema", "n_since_init", "n_reinit")))
        st, out = sckf_run_batched(st0, t, zk, speed, self.kp.sckf, gq, block=self.params.block)
        n_pad = n - c
        for f in ("x", "S", "t_ns", "started", "v_last", "nis_ema", "n_reinit"):
            getattr(self.sckf, f)[ss] = getattr(st, f)
        # padding rows counted as samples since (re)init: undo (they cannot re-initialise: no step, no update)
        self.sckf.n_since_init[ss] = st.n_since_init - n_pad
        used = (out.flags & FLAG_UPDATED) != 0
        eta = eta_of(out.z_post.reshape(-1, 2), z.reshape(-1, 2), used.ravel(), self.kp.eta_floor).reshape(used.shape)
        if self.params.pasckf.elevation == "integrated":
            el_t, el_last, el_st, el_zi = (self.el_t[ss], self.el_last[ss], self.el_started[ss], self.el_zi[ss])
            zr = integrated_elevation_lanes(self.sos_el, el_t, el_last, el_st, el_zi, t, out.x,
                                            (out.flags & FLAG_REINIT) != 0, c)
            self.el_t[ss], self.el_last[ss], self.el_started[ss], self.el_zi[ss] = el_t, el_last, el_st, el_zi
        else:
            zr = out.x[:, :, 4]
        res["pasckf_elevation"][:n, sub] = zr
        res["pasckf_sigma"][:n, sub] = out.sigma_zr
        res["eta"][:n, sub] = eta
        res["converged"][:n, sub] = ((out.flags & FLAG_CONVERGED) != 0).astype(float)
        res["gamma"][:n, sub] = gamma
        res["stroke_rate"][:n, sub] = out.x[:, :, 1] - out.x[:, :, 3]
        self.timers["pasckf"] += time.thread_time() - t0
        return res

    # ---- arbiter ---------------------------------------------------------------------------------------
    def _arbiter(self, slots: np.ndarray, cols: dict[str, np.ndarray], cnt: np.ndarray) -> FleetOutput:
        """roadstream.kernels.arbiter_rules.arbiter_step over the slots (paper or fusion mode)."""
        t0 = time.thread_time()
        N = int(cnt.max()) if cnt.size else 0
        A = slots.size
        names = [self.vehicles[s] for s in slots.tolist()]
        if N == 0:
            return FleetOutput(names, cnt, {k: np.zeros((0, A)) for k in ESTIMATE_COLUMNS}, np.zeros((0, A), np.int64))
        c = {k: v[:N] for k, v in cols.items()}
        c["pasckf_sigma_acc"] = np.full((N, A), self.sigma_acc_rms)  # the noise the filter assumes
        new, arb = arbiter_step(self.arb, self._lanes(ArbiterLanes, "arb_", slots), c, cnt)
        self._put("arb_", slots, new)
        out = {k: arb[k] if k in arb else c[k] for k in ESTIMATE_COLUMNS}
        self.timers["arbiter"] += time.thread_time() - t0
        return FleetOutput(names, cnt, out, c["t_ns"])


def _concat_outputs(parts: Sequence[FleetOutput]) -> FleetOutput:
    """Per vehicle, the rows of all parts in order, as one FleetOutput."""
    parts = [p for p in parts if p.counts.size and p.counts.max() > 0]
    if len(parts) == 1:
        return parts[0]
    if not parts:
        return FleetOutput([], np.zeros(0, np.int64), {k: np.zeros((0, 0)) for k in ESTIMATE_COLUMNS},
                           np.zeros((0, 0), np.int64))
    names: list[str] = []
    pos: dict[str, int] = {}
    for p in parts:
        for v in p.vehicles:
            if v not in pos:
                pos[v] = len(names)
                names.append(v)
    tot = np.zeros(len(names), np.int64)
    for p in parts:
        for i, v in enumerate(p.vehicles):
            tot[pos[v]] += p.counts[i]
    N = int(tot.max())
    cols = {k: np.full((N, len(names)), np.nan) for k in ESTIMATE_COLUMNS}
    t = np.zeros((N, len(names)), np.int64)
    fill = np.zeros(len(names), np.int64)
    for p in parts:
        for i, v in enumerate(p.vehicles):
            j, n = pos[v], int(p.counts[i])
            if n == 0:
                continue
            a = fill[j]
            t[a:a + n, j] = p.t_ns[:n, i]
            for k in ESTIMATE_COLUMNS:
                cols[k][a:a + n, j] = p.cols[k][:n, i]
            fill[j] += n
    return FleetOutput(names, tot, cols, t)


def class_phase(vehicle_id: str, update_every: int) -> int:
    """The vehicle's class-fit phase in fleet-ingest (stable across restarts): its fits are spread over the
    update interval instead of all landing in one tick. The single-vehicle chain equals a vehicle's ingest
    with ``Narx({"class_phase": class_phase(vehicle_id, update_every)})``."""
    return zlib.crc32(vehicle_id.encode()) % max(1, int(update_every))


# ---- the Zenoh service ---------------------------------------------------------------------------
