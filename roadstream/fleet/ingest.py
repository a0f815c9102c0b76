"""Fleet ingest: one process estimates the road under many vehicles, one batched kernel call per tick.

The vehicle half of a split graph (config/split_vehicle.yaml) publishes its resampled 100 Hz
grid as link frames on ``roadstream/@v1/vehicle/<id>/link/<name>`` (port ``estimate``:
acc_sprung, acc_unsprung, speed, distance, latitude, longitude, gap). Instead of one cloud
graph per vehicle (config/split_cloud.yaml: narx -> pasckf -> arbiter), the
:class:`FleetIngestService` subscribes to ``roadstream/@v1/vehicle/*/link/<name>`` and runs
the same chain for ALL vehicles at once in a :class:`FleetEstimator`:

* **slots**: a vehicle gets a slot (lane) the first time it is seen; capacity grows by
  doubling; every state array has the slot axis (NARX delay lines, road-class ring buffer,
  input high-pass, SCKF, the fusion blend's filter, the stages' held rows).
* **ticks**: every ``tick_s`` (default 0.1 s) the frames that arrived are concatenated per
  vehicle and the vehicles with pending samples are the *active lanes*. Each kernel is called
  ONCE per tick over the active lanes, vehicles on the fast (last) axis: NARX
  (:func:`~roadstream.kernels.narx_batched.narx_run_batched`), the input high-pass and the
  fusion's blend filter (:mod:`roadstream.kernels.sos_batched`), the PASCKF
  (:func:`~roadstream.kernels.sckf_batched.sckf_run_batched`, gq per vehicle per sample from
  the road class), the road-class bookkeeping and the fusion arbiter (numpy over (rows, lanes)).
  Only the road-class *fit* (a Welch PSD, once per vehicle per ``class_update_s``) runs as
  Python per vehicle: per fit, not per sample or frame. Each vehicle fits at its own phase
  (:func:`class_phase`), so vehicles that start together do not all fit in the same tick.
* **masking**: vehicles deliver different sample counts per tick. The tick's tables are
  padded to the largest count, ``counts[v]`` says how many rows lane v has. NARX and the
  high-passes skip padded rows (the lane's state does not move). The SCKF kernel has no
  per-lane count, so padding rows get t = the lane's last time (0 predict steps) and z = NaN
  (an invalid sample: the update is skipped and (x, S) kept); the only side effect, the
  samples-since-init counter, is corrected after the call, so a padded lane equals an unpadded
  run to the bit. Lanes with no rows for a kernel are left out of its call.
* **row alignment** as the stages do it (roadstream/stages/_delay.py): the NARX answers one sample late,
  the PASCKF pairs sample k + 1 with the state at k, so the estimate of row q leaves when row
  q + 2 has arrived. At a vehicle's end frame the held rows are flushed with NaN estimates,
  as the stages' flush does, so every input row comes out exactly once.

The result equals the single-vehicle chain narx (``class_phase`` = the vehicle's) -> pasckf
(``identify_s`` 0: fleet-ingest does not identify vehicles) -> arbiter (mode fusion) per vehicle
(tests/fleet/test_ingest.py: 1e-9 on the elevation).

**Estimate frames** (:func:`~roadstream.io.zenoh_codec.encode_frame`, one per vehicle per tick
with rows, port ``estimate``, ``seq`` 0, 1, ... per vehicle, an end frame after the vehicle's
end frame) on ``roadstream/@v1/vehicle/<id>/estimate/fleet``; columns (``ESTIMATE_COLUMNS``,
float64, t_ns int64 = the input row's time):

    elevation          the fused road elevation zr (m; NaN where there is none)
    sigma              its sigma (m)
    source             0 narx, 1 pasckf, 2 fused, 3 none (the /estimate/road contract)
    source_reason      the arbiter's code (SOURCE_NAMES of roadstream.kernels.arbiter)
    weight             the PASCKF's share of the blend
    road_class         the NARX's class (0 = A ... 7 = H)
    narx_elevation, narx_sigma, narx_gq      the NARX estimate, its sigma, the class Gd(n0) (m^3)
    pasckf_elevation, pasckf_sigma           the PASCKF zr and its posterior sigma (m)
    eta, converged, gamma, stroke_rate       Eq. 28, the NIS detector, the Q scale, zs' - zu' (m/s)
    speed, distance, latitude, longitude     the input row's (NaN where the frame had none)

**The per-frame path** is kept small, so that 1000 vehicles at 100 Hz fit one core with Zenoh
(docs/FLEET_INGEST.md, tools/fleet_ingest_bench.py): Zenoh queues the samples in a FIFO
channel the tick thread drains; a frame's header is decoded with the layout cached per header
(:mod:`roadstream.io.frame_fast`, exactly decode_frame's result); the frames of vehicles that
share a layout are copied into the tick's (rows, lanes) input tables in one numpy operation per
column (:meth:`FleetEstimator.step_tables`); the estimate frames are written from the output
tables with a cached header (byte for byte encode_frame's) and sent with ``session.put``
(one declared publisher per vehicle makes Zenoh match every *incoming* sample against them).

Errors (a frame that does not decode, a missing port or column, a wrong shape or dtype,
time going backwards) are logged and kept in ``FleetIngestService.errors`` naming the
vehicle, the field and the value; that frame is dropped and the other vehicles go on.

**Hostile input** (every rejection counted in ``FleetIngestService.stats``): whatever a frame's
bytes, decoding fails with a FrameError for that frame only (``bad_frames``); at most
``max_vehicles`` streams are open, a new vehicle beyond them is refused (``refused``), a
vehicle without a frame for ``idle_timeout_s`` (10 s while all slots are taken) is ended and
its slot freed (``evicted``; the state shrinks when at most a quarter is used), a vehicle whose
stream ended gives its slot back too; a frame must fit the vehicle's stream: the same stream id
(the optional ``stream`` of the link frame header) and a seq from 64 below to ``max_seq_jump``
above the next expected, else it is rejected (``seq_rejected``) or, an end frame, ignored
(``eos_ignored``); ``resync_frames`` consecutive frames of one other stream are a restarted
sender (``new_streams``: the old stream ends, the new one starts from a fresh state); a frame over
``max_frame_rows`` rows is dropped (``oversize``), and a vehicle's frames beyond ``max_tick_rows``
rows in a tick wait for the next ticks (the tick's tables are rows x vehicles: one fast sender
must not blow them up), up to 8 x ``max_tick_rows`` waiting (beyond: dropped, ``oversize``). ``roadstream fleet-ingest`` stops cleanly on SIGTERM as on Ctrl-C.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import threading
import time
import zlib
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from roadstream.core.batch import Batch

__all__ = [
    "ESTIMATE_COLUMNS",
    "FleetEstimator",
    "FleetIngestService",
    "FleetOutput",
    "FleetParams",
    "IngestError",
    "add_ingest_command",
    "cmd_fleet_ingest",
    "estimate_key",
]

log = logging.getLogger("roadstream.fleet.ingest")

REQUIRED = ("acc_sprung", "acc_unsprung", "speed")
OPTIONAL = ("gap", "distance", "latitude", "longitude")
_IN_COLS = (*REQUIRED, *OPTIONAL)
_NARX_NEW = ("narx_elevation", "narx_sigma", "narx_class", "narx_gq")
_PASCKF_NEW = ("pasckf_elevation", "pasckf_sigma", "eta", "converged", "gamma", "stroke_rate")
ESTIMATE_COLUMNS = ("elevation", "sigma", "source", "source_reason", "weight", "road_class", "narx_elevation",
                    "narx_sigma", "narx_gq", "pasckf_elevation", "pasckf_sigma", "eta", "converged", "gamma",
                    "stroke_rate", "speed", "distance", "latitude", "longitude")
_CONTRACT = np.array([0, 1, 0, 0, 0, 2], dtype=float)  # arbiter code -> contract source (roadstream/stages/arbiter.py)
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


@dataclass(frozen=True)
class FleetParams:
    """The chain's params, as the stages of config/split_cloud.yaml take them (arbiter: fusion)."""

    sigma_acc: float = 0.001  # pasckf sigma_acc (m/s^2); split_cloud.yaml: 0.001 (paper sensors)
    road_class: str = "C"  # nominal class of Q (gamma = 1)
    bias: str = "highpass"  # pasckf: "highpass" (inputs high-passed at highpass_hz), "states" or "none"
    highpass_hz: float = 0.02
    measurement_delay: int = 1
    max_gap_s: float = 1.0
    elevation: str = "integrated"  # pasckf: "integrated" (zr + HP(int zu' dt - zu)) or "posterior" (zr)
    elevation_hp_hz: float = 0.05
    narx_model: Path | None = None
    class_window_s: float = 10.0
    class_update_s: float = 1.0
    initial_class: str = "C"
    stagger_class_fits: bool = True  # each vehicle's class fits at its own phase (class_phase): no fit bursts
    warmup_s: float = 5.0
    eta_threshold: float = 0.1
    converge_timeout_s: float = 10.0
    fusion_model: Path | None = None
    blend_hz: float = 0.1  # arbiter fusion: narx + F(w diff(pasckf - narx)), F = HP/(1 - z^-1) (roadstream/stages/arbiter.py)
    settle_s: float = 10.0  # arbiter fusion: the PASCKF share ramps in over this after warm-up / class change
    vehicle: Any = None  # VehicleParams; None: the defaults (Table 2)
    block: int = 64  # SCKF lanes per block
    max_rows: int = 128  # a longer step is split into sub-steps of this many rows (same result)

    def __post_init__(self) -> None:
        if self.bias not in ("highpass", "states", "none"):
            raise ValueError(f"fleet params: bias {self.bias!r} unknown; known: highpass, states, none")
        if self.elevation not in ("integrated", "posterior"):
            raise ValueError(f"fleet params: elevation {self.elevation!r} unknown; known: integrated, posterior")
        if self.max_rows < 1 or self.block < 1:
            raise ValueError(f"fleet params: max_rows {self.max_rows} and block {self.block} must be >= 1")


# ---- ragged tables: (rows, lanes) padded arrays plus a row count per lane --------------------
def _gather(a: np.ndarray, start: np.ndarray, n_rows: int) -> np.ndarray:
    """out[i, l] = a[start[l] + i, l] (indices clipped to a's rows)."""
    if a.shape[0] == 0 or n_rows == 0:
        return np.zeros((n_rows, a.shape[1]), a.dtype)
    idx = np.minimum(start[None, :] + np.arange(n_rows)[:, None], a.shape[0] - 1)
    return np.take_along_axis(a, idx, axis=0)


class _Delay:
    """The stages' delay_merge on ragged tables: hold the last D rows per slot (right-aligned)."""

    def __init__(self, delay: int, cap: int) -> None:
        self.D = int(delay)
        self.h = np.zeros(cap, np.int64)
        self.held: dict[str, np.ndarray] = {}

    def grow(self, cap: int) -> None:
        self.h = np.concatenate([self.h, np.zeros(cap - self.h.size, np.int64)])
        for k, v in self.held.items():
            self.held[k] = np.concatenate([v, np.zeros((self.D, cap - v.shape[1]), v.dtype)], axis=1)

    def take(self, idx: np.ndarray) -> None:
        self.h = self.h[idx]
        self.held = {k: v[:, idx] for k, v in self.held.items()}

    def reset(self, i: int) -> None:
        self.h[i] = 0
        for v in self.held.values():
            v[:, i] = 0

    def _store(self, name: str, dtype: np.dtype) -> np.ndarray:
        if name not in self.held:
            self.held[name] = np.zeros((self.D, self.h.size), dtype)
        return self.held[name]

    def merge(self, slots: np.ndarray, cols: Mapping[str, np.ndarray], cnt: np.ndarray,
              est: Mapping[str, np.ndarray]) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """(output table, counts): row k of est estimates row k - D of the stream."""
        D = self.D
        if D == 0:
            return {**cols, **est}, cnt
        h = self.h[slots]
        n_out = np.maximum(h + cnt - D, 0)
        rows = int(n_out.max()) if n_out.size else 0
        start = D - h
        k0 = np.maximum(0, D - h)
        out: dict[str, np.ndarray] = {}
        for name, a in cols.items():
            store = self._store(name, a.dtype)
            comb = np.concatenate([store[:, slots], a], axis=0)
            out[name] = _gather(comb, start, rows)
            store[:, slots] = _gather(comb, cnt, D)
        for name, a in est.items():
            out[name] = _gather(a, k0, rows)
        self.h[slots] = np.minimum(D, h + cnt)
        return out, n_out

    def flush(self, slots: np.ndarray, nan_cols: Sequence[str]) -> tuple[dict[str, np.ndarray], np.ndarray]:
        h = self.h[slots].copy()
        rows = int(h.max()) if h.size else 0
        out = {name: _gather(store[:, slots], self.D - h, rows) for name, store in self.held.items()}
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
        from scipy.signal import butter

        from roadstream.kernels.narx import load_model
        from roadstream.kernels.pasckf import PasckfParams
        from roadstream.kernels.road_class import RoadClassParams
        from roadstream.kernels.road_model import class_gq
        from roadstream.kernels.sckf import SckfParams

        p = params or FleetParams()
        self.params = p
        self.model = load_model(p.narx_model)
        self.rcp = RoadClassParams(window_s=p.class_window_s,
                                   update_every=max(1, int(round(p.class_update_s / 0.01))),
                                   initial_class=p.initial_class)
        by_class = self.model.metadata.get("val_residual_std_by_class_m", {}) if isinstance(
            self.model.metadata, dict) else {}
        self.sigma_by_class = np.array([float(by_class.get(c, self.model.residual_std_m)) for c in "ABCDEFGH"])
        kw: dict[str, Any] = dict(sigma_acc=(p.sigma_acc, p.sigma_acc), gq_nominal=class_gq(p.road_class),
                                  estimate_bias=p.bias == "states", max_gap_s=p.max_gap_s)
        if p.vehicle is not None:
            kw["vehicle"] = p.vehicle
        self.kp = PasckfParams(sckf=SckfParams(**kw))
        self.sos_in = butter(2, p.highpass_hz, btype="highpass", fs=100.0, output="sos") if p.bias == "highpass" \
            else None
        self.sos_el = butter(2, p.elevation_hp_hz, btype="highpass", fs=100.0, output="sos")
        from roadstream.kernels.arbiter import FusionTable, increment_blend_sos

        self.sos_arb = increment_blend_sos(p.blend_hz)

        if p.fusion_model is None:
            from importlib import resources

            text = (resources.files("roadstream") / "models" / "fusion_v2.json").read_text()
        else:
            text = Path(p.fusion_model).read_text()
        self.fusion = FusionTable.from_json(json.loads(text), p.fusion_model or "roadstream/models/fusion_v2.json")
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
            self.d_pasckf = _Delay(self.params.measurement_delay, cap)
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
            ("rc_y", 0.0, (self.R,), float), ("rc_ds", 0.0, (self.R,), float), ("rc_n", 0, (), np.int64),
            ("rc_cls", -1, (), np.int64), ("rc_phase", 0, (), np.int64), ("rc_gd", math.nan, (), float),
            ("hp_zi", 0.0, (2, nsec, 2), float),  # (channel, section, 2)
            ("el_t", 0, (), np.int64), ("el_last", 0.0, (3,), float), ("el_started", False, (), bool),
            ("el_zi", 0.0, (self.sos_el.shape[0], 2), float), ("arb_zi", 0.0, (self.sos_arb.shape[0], 2), float),
            ("arb_dprev", math.nan, (), float),  # the lane's last pasckf - narx
            ("arb_t0", -1, (), np.int64),
            ("arb_cls", -1, (), np.int64),  # NARX class of the lane's last row
            ("arb_since", 0, (), np.int64),  # ... and since when (ns)
            ("last_t", np.iinfo(np.int64).min, (), np.int64),
        )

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
        from roadstream.kernels.narx_batched import narx_run_batched

        t0 = time.thread_time()
        st, y = narx_run_batched(self.model, self.narx.take(slots), cols["acc_sprung"], cols["acc_unsprung"], cnt,
                                 cols["gap"])
        self.narx.acc[slots], self.narx.y[slots], self.narx.n[slots] = st.acc, st.y, st.n
        t1 = time.thread_time()
        self.timers["narx"] += t1 - t0
        ci = self._road_class(slots, y, cols["speed"], cnt)
        gq = 16e-6 * 4.0 ** ci.astype(float)
        self.timers["road_class"] += time.thread_time() - t1
        return {"narx_elevation": y, "narx_sigma": self.sigma_by_class[ci], "narx_class": ci.astype(float),
                "narx_gq": gq}

    def _road_class(self, slots: np.ndarray, y: np.ndarray, v: np.ndarray, cnt: np.ndarray) -> np.ndarray:
        """road_class_run for every lane: ring buffer writes vectorised, one Python fit per update instant."""
        p, R, W, U = self.rcp, self.R, self.W, self.rcp.update_every
        N, A = y.shape
        ds = np.where(np.isfinite(v), np.abs(v), 0.0) * p.dt
        n0 = self.rc_n[slots]
        rows = np.arange(N)[:, None]
        m = rows < cnt[None, :]
        ri, li = np.nonzero(m)
        pos = (n0[li] + ri) % R
        self.rc_y[slots[li], pos] = y[ri, li]
        self.rc_ds[slots[li], pos] = ds[ri, li]
        cls = np.broadcast_to(self.rc_cls[slots], (N, A)).copy()
        # update after sample g when (g + 1 + phase) % U == 0 (and g + 1 >= W): row i = g - n0
        first = (-(n0 + 1 + self.rc_phase[slots])) % U
        fit_rows, fit_lanes = [], []
        for k in range(N // U + 2):
            i = first + k * U
            ok = (i < cnt) & (n0 + i + 1 >= W)
            fit_rows.append(i[ok])
            fit_lanes.append(np.flatnonzero(ok))
        fr, fl = np.concatenate(fit_rows), np.concatenate(fit_lanes)
        order = np.lexsort((fr, fl))
        for i, lane in zip(fr[order].tolist(), fl[order].tolist()):
            s = int(slots[lane])
            g = int(n0[lane]) + i
            idx = np.arange(g + 1 - W, g + 1) % R
            f = _fit_gd(p, self.rc_y[s, idx], self.rc_ds[s, idx])
            self.fits += 1
            if math.isfinite(f) and f > 0:
                self.rc_gd[s] = f
                c = math.log(f / 16e-6, 4.0)
                k_cls = int(self.rc_cls[s])
                if k_cls < 0 or abs(c - k_cls) > 0.5 + p.hysteresis:
                    self.rc_cls[s] = int(min(max(round(c), 0), 7))
                    cls[i:, lane] = self.rc_cls[s]
        self.rc_n[slots] = n0 + cnt
        return np.where(cls >= 0, cls, "ABCDEFGH".index(p.initial_class))

    # ---- PASCKF ------------------------------------------------------------------------------------
    def _pasckf(self, slots: np.ndarray, cols: dict[str, np.ndarray], cnt: np.ndarray) -> dict[str, np.ndarray]:
        from roadstream.kernels.elevation_batched import integrated_elevation_lanes
        from roadstream.kernels.sckf import FLAG_CONVERGED, FLAG_REINIT, FLAG_UPDATED
        from roadstream.kernels.sckf_batched import SckfBatchState, sckf_run_batched
        from roadstream.kernels.sos_batched import sos_run_lanes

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
        if self.sos_in is not None:
            bad = ~np.isfinite(z)
            zi = np.ascontiguousarray(self.hp_zi[ss].transpose(1, 0, 2, 3))  # (2, A', nsec, 2)
            zf = np.empty_like(z)
            for ch in range(2):
                zf[:, :, ch] = sos_run_lanes(self.sos_in, zi[ch], np.where(bad[:, :, ch], 0.0, z[:, :, ch]), c)
            self.hp_zi[ss] = zi.transpose(1, 0, 2, 3)
            zf[bad] = np.nan  # the filter still skips what was not measured
            z = zf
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
        num = np.sqrt(np.sum((out.z_post - z) ** 2, axis=2))
        den = np.maximum(np.sqrt(np.sum(z * z, axis=2)), self.kp.eta_floor)
        with np.errstate(invalid="ignore", over="ignore"):
            eta = num / den
        eta = np.where(used & np.isfinite(eta), eta, np.inf)
        if self.params.elevation == "integrated":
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

    # ---- arbiter (fusion) ----------------------------------------------------------------------------
    def _settled(self, slots: np.ndarray, t: np.ndarray, ci: np.ndarray, cnt: np.ndarray,
                 warm_end: np.ndarray) -> np.ndarray:
        """Per (row, lane): the fusion's PASCKF-share ramp (roadstream.kernels.arbiter.settle_ramp)."""
        from roadstream.kernels.arbiter import settle_ramp

        ramp, self.arb_cls[slots], self.arb_since[slots] = settle_ramp(
            t, ci, cnt, self.arb_cls[slots], self.arb_since[slots], warm_end, self.params.settle_s)
        return ramp

    def _arbiter(self, slots: np.ndarray, cols: dict[str, np.ndarray], cnt: np.ndarray) -> FleetOutput:
        from roadstream.kernels.arbiter import FUSED, NARX_INVALID, NARX_UNCONVERGED, NARX_WARMUP, PASCKF, blend_increments
        from roadstream.kernels.sos_batched import sos_run_lanes

        t0 = time.thread_time()
        N = int(cnt.max()) if cnt.size else 0
        A = slots.size
        names = [self.vehicles[s] for s in slots.tolist()]
        if N == 0:
            return FleetOutput(names, cnt, {k: np.zeros((0, A)) for k in ESTIMATE_COLUMNS}, np.zeros((0, A), np.int64))
        c = {k: v[:N] for k, v in cols.items()}
        m = np.arange(N)[:, None] < cnt[None, :]
        t = c["t_ns"]
        t0s = self.arb_t0[slots]
        t0s = np.where((t0s < 0) & (cnt > 0), t[0], t0s)
        self.arb_t0[slots] = t0s
        el = t - t0s[None, :]
        warm_ns = int(round(self.params.warmup_s * 1e9))
        warm = el < warm_ns
        late = el >= int(round(self.params.converge_timeout_s * 1e9))
        zn_raw = c["narx_elevation"]
        zn = np.where(np.isfinite(zn_raw), zn_raw, 0.0)
        # validity as the stage's: both estimates finite (the blend itself is below, once the shares are known)
        zp_raw = c["pasckf_elevation"]
        ok = np.isfinite(zp_raw) & np.isfinite(zn_raw)
        zp = np.where(ok, zp_raw, np.nan)
        sp, e = c["pasckf_sigma"], c["eta"]
        conv = c["converged"] > 0.5
        cls = c["narx_class"]
        ci = np.clip(np.where(np.isfinite(cls), cls, 2.0), 0, 7).astype(int)
        valid = np.isfinite(zp) & np.isfinite(e) & np.isfinite(sp)
        source = np.full((N, A), FUSED, np.int8)
        w_tab, s_tab = self.fusion.lookup(ci.ravel(), c["speed"].ravel(),
                                          np.full(ci.size, self.sigma_acc_rms))
        w_tab, s_tab = w_tab.reshape(ci.shape), s_tab.reshape(ci.shape)
        weight = np.clip(np.nan_to_num(w_tab * self._settled(slots, t, ci, cnt, t0s + warm_ns), nan=0.0), 0.0, 1.0)
        for mask, code in ((late & ~conv, NARX_UNCONVERGED), (~valid, NARX_INVALID), (warm, NARX_WARMUP)):
            source[mask] = code
            weight[mask] = 0.0
        # narx + F(w diff(pasckf - narx)), as roadstream/stages/arbiter.py: the share weights the increments
        d = np.where(ok & ~warm & m, zp_raw - zn, np.nan)
        inc, self.arb_dprev[slots] = blend_increments(d, self.arb_dprev[slots], cnt)
        share = np.where(source == FUSED, weight, 0.0)
        zi = self.arb_zi[slots]
        est = zn + sos_run_lanes(self.sos_arb, zi, np.ascontiguousarray(share * inc), cnt)
        self.arb_zi[slots] = zi
        code = source.astype(int)
        src = _CONTRACT[code]
        sn = c["narx_sigma"]
        sigma = np.where(code == PASCKF, sp, sn)
        sigma = np.where(code == FUSED, s_tab, sigma)
        none = ~np.isfinite(zn_raw) & (weight < 1.0)
        out = {"elevation": np.where(none, np.nan, est), "sigma": sigma, "source": np.where(none, 3.0, src),
               "source_reason": code.astype(float), "weight": weight, "road_class": cls,
               "narx_elevation": zn_raw, "narx_sigma": sn, "narx_gq": c["narx_gq"],
               "pasckf_elevation": c["pasckf_elevation"], "pasckf_sigma": sp, "eta": e,
               "converged": c["converged"], "gamma": c["gamma"], "stroke_rate": c["stroke_rate"],
               "speed": c["speed"], "distance": c["distance"], "latitude": c["latitude"],
               "longitude": c["longitude"]}
        del m
        self.timers["arbiter"] += time.thread_time() - t0
        return FleetOutput(names, cnt, out, t)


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


def _fit_gd(params: Any, y: np.ndarray, ds: np.ndarray) -> float:
    """road_class._fit without the confidence statistics: the same Gd(n0), the same arithmetic."""
    from roadstream.analysis.iso8608 import N0
    from roadstream.analysis.psd import displacement_psd, resample_to_distance

    dist = np.cumsum(ds)
    if not np.all(np.isfinite(y)) or dist[-1] - dist[0] < params.min_distance_m:
        return math.nan
    try:
        _, z = resample_to_distance(dist, y, params.dx)
        psd = displacement_psd(z, params.dx, segment_m=params.segment_m)
    except ValueError:
        return math.nan
    n_lo, n_hi = float(params.band[0]), float(params.band[1])
    nyq = 0.5 / psd.dx
    sel = np.flatnonzero((psd.n >= n_lo) & (psd.n <= n_hi) & (psd.n > 0) & (psd.n < nyq * (1 - 1e-9)))
    if sel.size == 0:
        return math.nan
    return float(np.mean(psd.g[sel] * (psd.n[sel] / N0) ** 2.0))


# ---- the Zenoh service ---------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class _Plan:
    """How a frame layout's port feeds the input tables (cached per layout)."""

    port: Any  # frame_fast.PortLayout
    size: int  # frame bytes
    ok: bool  # every REQUIRED column present, every input column (rows,) numbers: the bulk path applies
    t_off: int
    cols: tuple[tuple[str, int, np.dtype], ...]  # (input column, byte offset, dtype)


def _column(buf: np.ndarray, off: int, dt: np.dtype, r: int, k: int, m: int) -> np.ndarray:
    """(k, m * r): the column at byte ``off`` of k vehicles' m frames each (rows ``buf``, one frame per row)."""
    return buf[:, off:off + r * dt.itemsize].view(dt).reshape(k, m * r)


def _plan(lay: Any, port: str) -> _Plan | None:
    pl = lay.port(port)
    if pl is None:
        return None
    by = {}
    for name, dt, shape, off in pl.columns:
        by[name] = (dt, shape, off)  # a repeated name: the last wins, as in the batch's dict
    ok = all(c in by for c in REQUIRED) and all(
        by[c][1] == (pl.rows,) and by[c][0].kind in "fiub" and by[c][0].itemsize > 0 for c in _IN_COLS if c in by)
    cols = tuple((c, by[c][2], by[c][0]) for c in _IN_COLS if c in by)
    return _Plan(pl, lay.size, ok, pl.t_off, cols)


_PRESSURE_IDLE_S = 10.0  # while every slot is taken, a vehicle this long without a frame makes room
_DUP_WINDOW = 64  # a seq at most this far below the next expected is a duplicate; further below: another stream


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


class FleetIngestService:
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

    def __init__(self, session: Any, link: str = "main", tick_s: float = 0.1, params: FleetParams | None = None,
                 port: str = "estimate", out_name: str = "fleet", handler: str = "fifo",
                 fifo_capacity: int = 1 << 17, publish: str = "session", *, max_vehicles: int = 5000,
                 idle_timeout_s: float = 300.0, max_seq_jump: int = 1000, resync_frames: int = 3,
                 max_frame_rows: int = 2000, max_tick_rows: int = 2000, clock: Any = time.monotonic) -> None:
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
        self.key = f"roadstream/@v1/vehicle/*/link/{link}"
        self.stats = {"frames": 0, "samples_in": 0, "samples_out": 0, "frames_out": 0, "errors": 0, "lost": 0,
                      "duplicates": 0, "ticks": 0, "late_ticks": 0, "ended": 0, "max_backlog": 0,
                      # rejections (each also counted in "errors" where it is logged):
                      "bad_frames": 0,  # frames that do not decode (FrameError): that frame only
                      "refused": 0,  # frames of a new vehicle while max_vehicles streams are open, or a bad id
                      "evicted": 0,  # vehicles ended after idle_timeout_s without a frame (slot freed)
                      "seq_rejected": 0,  # frames outside the stream's seq window or of another stream id
                      "eos_ignored": 0,  # end frames of another stream / outside the window / of no stream
                      "new_streams": 0,  # a vehicle's stream replaced after resync_frames consistent frames
                      "oversize": 0,  # frames over max_frame_rows rows, or over 8 x max_tick_rows waiting
                      "vehicles": 0}  # streams open now
        self.timers = {"receive": 0.0, "decode": 0.0, "tick": 0.0, "kernels": 0.0, "encode_publish": 0.0,
                       "collect": 0.0}
        self.tick_durations: deque[float] = deque(maxlen=100_000)
        self.errors: deque[str] = deque(maxlen=100)
        self._lock = threading.Lock()
        self._tick_lock = threading.Lock()
        self._queue: deque[tuple[str, bytes]] = deque()  # (vehicle, payload) in arrival order
        self._carry: list[tuple[str, bytes]] = []  # frames of a vehicle whose stream ends this tick: the next's
        self._later: dict[str, list[Any]] = {}  # accepted frames over max_tick_rows: the next tick's (None: end)
        self._vid_of: dict[str, str] = {}
        self._decoder = FrameDecoder()
        self._plans: dict[int, tuple[Any, _Plan | None]] = {}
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
        self._sub: Any = None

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

    def _vid(self, key: str) -> str:
        vid = self._vid_of.get(key)
        if vid is None:
            parts = key.split("/")
            vid = parts[3] if len(parts) > 3 else "?"
            if len(self._vid_of) >= 4 * self.max_vehicles:  # bounded: fake ids must not grow it
                self._vid_of.clear()
            self._vid_of[key] = vid
        return vid

    def _on_sample(self, sample: Any) -> None:
        t0 = time.thread_time()
        try:
            self._queue.append((self._vid(str(sample.key_expr)), sample.payload.to_bytes()))
        except Exception as exc:  # noqa: BLE001 - never raise into Zenoh's thread
            self._error(f"failed on a frame: {exc}")
        self.timers["receive"] += time.thread_time() - t0

    def on_frame(self, vid: str, payload: bytes) -> None:
        """Queue one link frame of vehicle ``vid``; the next tick decodes it (the Zenoh callback calls this)."""
        self._queue.append((vid, payload))

    def _drain(self) -> list[tuple[str, bytes]]:
        """Everything received so far, in arrival order (the FIFO channel first, then the queue)."""
        out: list[tuple[str, bytes]] = []
        sub = self._sub
        if self.handler == "fifo" and sub is not None:
            recv, vid = sub.try_recv, self._vid
            try:
                while (s := recv()) is not None:
                    out.append((vid(str(s.key_expr)), s.payload.to_bytes()))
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
        """Decode the frames' headers, check stream ids and sequence numbers: {vehicle: [(plan, payload), ...]},
        ended (``ending``: vehicles ended anyway, e.g. idle).

        A vehicle's stream is its first frame's stream id and seq. A frame fits it when it has the same
        stream id and a seq from 64 below the next expected (a duplicate, dropped) to ``max_seq_jump``
        above it (frames were lost). A frame that does not fit is rejected (``seq_rejected``), and an end
        frame that does not fit is ignored (``eos_ignored``): one forged or garbled frame neither ends
        nor silences a vehicle. ``resync_frames`` consecutive non-fitting frames of one stream id and
        consecutive seqs are a new stream (a restarted sender): the old one ends this tick and those
        frames start the new one next tick (``new_streams``).
        """
        from roadstream.io.zenoh_codec import FrameError

        read, plans, port = self._decoder.read, self._plans, self.port
        streams, st = self._streams, self.stats
        now = self.clock()
        window, max_v, max_rows, max_tick = self.max_seq_jump, self.max_vehicles, self.max_frame_rows, \
            self.max_tick_rows
        per: dict[str, list] = {v: [] for v in ending}
        ended: dict[str, None] = dict.fromkeys(ending)
        tick = self.stats["ticks"]
        frames = samples = refused = 0
        later, self._later = self._later, {}
        for vid, items in later.items():  # frames deferred last tick (over max_tick_rows) go first, in order
            s = streams.get(vid)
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
                if s.rows + r > max_tick:
                    self._later[vid] = items[k:]
                    break
                s.rows += r
                fr.append(it)
                samples += r
        later = self._later
        for vid, payload in raw:
            try:
                seq, sid, lay, data = read(payload)
            except FrameError as exc:
                st["bad_frames"] += 1
                self._error(f"vehicle {vid!r}: frame dropped, does not decode: {exc}")
                continue
            except Exception as exc:  # noqa: BLE001 - whatever the bytes, only this frame is lost
                st["bad_frames"] += 1
                self._error(f"vehicle {vid!r}: frame dropped, does not decode: {type(exc).__name__}: {exc}")
                continue
            s = streams.get(vid)
            if s is None:
                if lay.eos:  # nothing to end
                    st["eos_ignored"] += 1
                    continue
                if len(streams) >= max_v or len(vid) > 128:
                    refused += 1
                    continue
                s = streams[vid] = _Stream(seq, sid, now)
            elif s.ending:  # its stream ends this tick: the frame belongs to the next one
                self._carry.append((vid, payload))
                continue
            nxt = s.next
            if seq == nxt and sid == s.stream:  # the usual case
                s.next = seq + 1
                s.seen = now
                if s.cand is not None:
                    s.cand = None
            elif sid == s.stream and nxt - _DUP_WINDOW <= seq <= nxt + window:
                s.seen = now
                s.cand = None
                if seq < nxt:
                    st["duplicates"] += 1
                    continue
                if seq > nxt:
                    st["lost"] += seq - nxt
                    log.warning("fleet-ingest: vehicle %r: %d frame(s) lost (expected %d, got %d)", vid,
                                seq - nxt, nxt, seq)
                s.next = seq + 1
            else:
                if lay.eos:
                    st["eos_ignored"] += 1
                    self._error(f"vehicle {vid!r}: end frame ignored: stream {sid!r} seq {seq} does not fit its "
                                f"stream {s.stream!r} (next seq {nxt}, window {window})")
                    continue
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
                continue
            frames += 1
            fr = per.get(vid)
            if fr is None:
                fr = per[vid] = []
            if lay.eos:
                if vid in later:  # after its deferred frames
                    later[vid].append(None)
                    continue
                ended[vid] = None
                s.ending = True
                continue
            hit = plans.get(id(lay))
            if hit is None or hit[0] is not lay:
                if len(plans) > 8192:
                    plans.clear()
                hit = plans[id(lay)] = (lay, _plan(lay, port))
            pl = hit[1]
            if pl is not None and pl.port.rows:
                r = pl.port.rows
                if s.tick != tick:
                    s.tick, s.rows = tick, 0
                if r > max_rows or vid in later or s.rows + r > max_tick:
                    if r <= max_rows and self._defer(vid, (pl, data), r):
                        continue
                    st["oversize"] += 1
                    self._error(f"vehicle {vid!r}: frame {seq} dropped: {r} rows (limits: {max_rows} a frame, "
                                f"{max_tick} a vehicle a tick and {8 * max_tick} waiting)")
                    continue
                s.rows += r
                fr.append((pl, data))
                samples += r
        if refused:
            st["refused"] += refused
            self._error(f"{refused} frame(s) of new vehicles refused: {len(streams)} streams open "
                        f"(max_vehicles {max_v}) or a vehicle id over 128 characters")
        st["frames"] += frames
        st["samples_in"] += samples
        # the old order of the ended list: first arrival in the tick
        return per, [v for v in per if v in ended]

    def _collect(self, per: dict[str, list]) -> tuple[list[str], np.ndarray, dict[str, np.ndarray]]:
        """The tick's input tables: lanes of vehicles whose frames share a layout are filled in bulk."""
        est = self.estimator
        groups: dict[tuple[int, int], tuple[_Plan, list[str], list[bytes]]] = {}
        blocks: list[tuple[list[str], int, dict[str, np.ndarray]]] = []  # (vehicles, rows, {col: (k, rows)})
        for vid, fr in per.items():
            if not fr:
                continue
            p0 = fr[0][0]
            if p0.ok and all(p is p0 for p, _ in fr):
                g = groups.get((id(p0), len(fr)))
                if g is None:
                    g = groups[(id(p0), len(fr))] = (p0, [], [])
                g[1].append(vid)
                g[2].extend(d for _, d in fr)
            else:
                b = self._slow_batch(vid, fr)
                if b is not None:
                    cols = {"t_ns": b.t_ns[None, :]}
                    for c in _IN_COLS:
                        if c in b:
                            cols[c] = np.asarray(b[c], float)[None, :]
                    blocks.append(([vid], len(b), cols))
        for (_, m), (pl, vids, datas) in groups.items():
            k, r = len(vids), pl.port.rows
            buf = np.frombuffer(b"".join(datas), np.uint8).reshape(k * m, pl.size)
            t = _column(buf, pl.t_off, np.dtype("<i8"), r, k, m).astype(np.int64)
            cols = {"t_ns": t}
            for c, off, dt in pl.cols:
                cols[c] = _column(buf, off, dt, r, k, m)
            bad = est.check_tables(vids, np.full(k, m * r, np.int64), {"t_ns": t.T})
            if bad.any():
                for i in np.flatnonzero(bad).tolist():
                    self._slow_batch(vids[i], [(pl, d) for d in datas[i * m:(i + 1) * m]])  # reports it
                keep = np.flatnonzero(~bad)
                vids = [vids[i] for i in keep.tolist()]
                cols = {c: a[keep] for c, a in cols.items()}
            if vids:
                blocks.append((vids, m * r, cols))
        A = sum(len(v) for v, _, _ in blocks)
        N = max((r for _, r, _ in blocks), default=0)
        tab = est.empty_tables(N, A)
        vehicles: list[str] = []
        cnt = np.zeros(A, np.int64)
        a0 = 0
        for vids, r, cols in blocks:
            k = len(vids)
            for c, a in cols.items():
                tab[c][:r, a0:a0 + k] = a.T
            cnt[a0:a0 + k] = r
            vehicles.extend(vids)
            a0 += k
        return vehicles, cnt, tab

    def _slow_batch(self, vid: str, fr: list) -> Batch | None:
        """A vehicle's batch of this tick the general way (frames of differing layouts, odd columns); None
        (reported) when it cannot be estimated."""
        try:
            batches = [pl.port.batch(d) for pl, d in fr]
            b = batches[0] if len(batches) == 1 else _concat_any(batches)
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
        self.stats["vehicles"] = len(self._streams)
        if self._suppressed:
            log.error("fleet-ingest: %d more error(s) this tick, not logged (counted in stats)", self._suppressed)
        return out

    def _publisher(self, vid: str) -> Any:
        """The callable that publishes one estimate frame of ``vid``.

        ``publish="session"`` (default): ``session.put`` on the vehicle's key (a cached KeyExpr).
        Declaring one Zenoh publisher per vehicle (``publish="publisher"``) costs the session's
        receive thread ~100 us per *incoming* frame at 1000 vehicles (Zenoh matches every
        incoming sample against the declared publishers), so the session put is the default.
        """
        pub = self._pubs.get(vid)
        if pub is None:
            import zenoh

            from roadstream.io.zenoh_codec import FRAME_SCHEMA

            enc = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(FRAME_SCHEMA)
            if self.publish == "publisher":
                p = self.session.declare_publisher(
                    estimate_key(vid, self.out_name), encoding=enc,
                    congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
                self._declared.append(p)
                pub = p.put
            else:
                put, ke, cc = self.session.put, zenoh.KeyExpr(estimate_key(vid, self.out_name)), \
                    zenoh.CongestionControl.BLOCK

                def pub(payload: bytes, put: Any = put, ke: Any = ke, enc: Any = enc, cc: Any = cc) -> None:
                    put(ke, payload, encoding=enc, congestion_control=cc)
            self._pubs[vid] = pub
        return pub

    def _publish(self, out: FleetOutput, ended: Sequence[str]) -> None:
        from roadstream.io.zenoh_codec import encode_frame

        cnt = out.counts
        lanes = np.flatnonzero(cnt > 0)
        fast = out.t_ns.dtype == np.int64 and all(out.cols[k].dtype == np.float64 for k in ESTIMATE_COLUMNS)
        osq = self._out_seq
        for n in np.unique(cnt[lanes]).tolist():
            sel = lanes[cnt[lanes] == n]
            vids = [out.vehicles[i] for i in sel.tolist()]
            seqs = [osq.get(v, 0) for v in vids]
            if fast:
                frames = self._encoder.frames(seqs, sel, n, out.t_ns, out.cols)
            else:
                frames = [encode_frame(s, {"estimate": out.batch(i)}) for s, i in zip(seqs, sel.tolist())]
            for vid, seq, f in zip(vids, seqs, frames):
                self._publisher(vid)(f)
                osq[vid] = seq + 1
            self.stats["frames_out"] += len(vids)
            self.stats["samples_out"] += n * len(vids)
        for vid in ended:
            seq = osq.get(vid, 0)
            self._publisher(vid)(encode_frame(seq, {}, eos=True, reason=self._end_reason.get(vid, "end_of_stream")))
            osq[vid] = seq + 1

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

            self._sub = self.session.declare_subscriber(self.key, zenoh.handlers.FifoChannel(self.fifo_capacity))
        else:
            self._sub = self.session.declare_subscriber(self.key, self._on_sample)
        self._thread = threading.Thread(target=self._loop, name="fleet-ingest-tick", daemon=True)
        self._thread.start()
        return self

    def stop(self, final_tick: bool = True) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=10.0)
            self._thread = None
        if self._sub is not None:
            try:
                if self.handler == "fifo":  # keep what the channel holds for the final tick
                    with self._tick_lock:
                        self._queue.extend(self._drain())
                self._sub.undeclare()
            except Exception:  # noqa: BLE001 - the session may be closed
                pass
            self._sub = None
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

    def report(self) -> dict[str, Any]:
        d = np.array(self.tick_durations) if self.tick_durations else np.zeros(1)
        return {"stats": dict(self.stats), "timers": {**self.timers, **self.estimator.timers},
                "vehicles": self.estimator.live, "fits": self.estimator.fits,
                "tick_p50_s": float(np.percentile(d, 50)), "tick_p99_s": float(np.percentile(d, 99)),
                "tick_max_s": float(d.max())}


def _concat_any(batches: list[Batch]) -> Batch:
    """Concatenate a vehicle's batches of one tick (columns in the first batch's order; all must match)."""
    names = batches[0].columns
    for b in batches[1:]:
        if set(b.columns) != set(names):
            raise IngestError(f"frames of one tick carry different columns: {list(names)} vs {list(b.columns)}")
    return Batch.concat([b.select(names) for b in batches])


# ---- CLI -----------------------------------------------------------------------------------------
def cmd_fleet_ingest(args: argparse.Namespace) -> int:
    """``roadstream fleet-ingest --listen ENDPOINT [--connect ...] [--link main] [--tick-ms 100]``.

    Runs until ``--duration`` is over, Ctrl-C or SIGTERM (a clean stop: the final tick, the stats
    printed and written, exit 0)."""
    import signal

    from roadstream.core.graph import ZenohSettings
    from roadstream.io.zenoh_session import open_session

    vehicle = None
    if getattr(args, "vehicle_params", None):
        from roadstream.physics.vehicle import VehicleParams

        vehicle = VehicleParams.from_yaml(args.vehicle_params)
    params = FleetParams(sigma_acc=args.sigma_acc, vehicle=vehicle)
    stop = threading.Event()
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        session = open_session(ZenohSettings(mode="peer", listen=tuple(args.listen or ()),
                                             connect=tuple(args.connect or ())))
        limits = {k: getattr(args, k) for k in ("max_vehicles", "idle_timeout_s", "max_seq_jump")
                  if getattr(args, k, None) is not None}
        svc = FleetIngestService(session, link=args.link, tick_s=args.tick_ms / 1000.0, params=params,
                                 **limits).start()
        print(f"fleet-ingest: listening on {svc.key} (tick {args.tick_ms:g} ms)", file=sys.stderr, flush=True)
        t_end = time.monotonic() + args.duration if args.duration > 0 else math.inf
        try:
            while not stop.is_set() and time.monotonic() < t_end:
                stop.wait(min(0.2, max(0.0, t_end - time.monotonic())))
        except KeyboardInterrupt:
            pass
        finally:
            svc.stop()
            rep = svc.report()
            if args.stats_json:
                Path(args.stats_json).write_text(json.dumps(rep, indent=1))
            print(json.dumps(rep["stats"]), file=sys.stderr, flush=True)
            session.close()
    finally:
        for sig, prev in previous.items():
            signal.signal(sig, prev)
    return 1 if svc.stats["errors"] and args.strict else 0


def add_ingest_command(sub: Any) -> argparse.ArgumentParser:
    """Add ``fleet-ingest`` to an argparse subparsers object (sets ``func=cmd_fleet_ingest``)."""
    s = sub.add_parser("fleet-ingest", help="estimate the road under many vehicles at once from their link frames "
                                            "(one batched kernel call per tick)")
    s.add_argument("--listen", action="append", required=True, metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7461 (repeatable)")
    s.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="endpoint to connect to")
    s.add_argument("--link", default="main", help="link name: subscribes to roadstream/@v1/vehicle/*/link/<name>")
    s.add_argument("--tick-ms", type=float, default=100.0, help="how often the vehicles are estimated (ms)")
    s.add_argument("--sigma-acc", type=float, default=0.001, help="accelerometer noise sigma (m/s^2)")
    s.add_argument("--vehicle-params", default=None, help="vehicle parameter file (YAML); default: Table 2")
    s.add_argument("--max-vehicles", dest="max_vehicles", type=int, default=5000,
                   help="most vehicles estimated at once; frames of further new vehicles are refused (counted)")
    s.add_argument("--idle-timeout", dest="idle_timeout_s", type=float, default=300.0, metavar="S",
                   help="a vehicle without a frame for this long is ended and its slot freed (s)")
    s.add_argument("--max-seq-jump", dest="max_seq_jump", type=int, default=1000, metavar="N",
                   help="a frame more than N ahead of the expected seq is rejected (counted), not followed")
    s.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: until Ctrl-C)")
    s.add_argument("--stats-json", default=None, help="write the counters and timers here at exit")
    s.add_argument("--strict", action="store_true", help="exit 1 when any frame was rejected")
    s.set_defaults(func=cmd_fleet_ingest)
    return s
