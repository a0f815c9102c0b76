"""Smoother stage: the square-root cubature RTS smoother over a sliding window, for reprocessing recordings."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage
from roadstream.kernels.sckf import SckfState, sckf_init
from roadstream.kernels.sckf_numba import SckfTrace, sckf_run_traced
from roadstream.kernels.smoother import srcks_smooth

from .pasckf import (
    IdentifyParams,
    SensorFilterParams,
    filter_example_input,
    highpass_inputs,
    identified_sigma,
    identify_vehicle,
    input_highpass,
    sckf_params,
)

NEW = ("smoother_elevation", "smoother_sigma")
_Z = ("_smoother_zs", "_smoother_zu")  # the high-passed accelerations of rows waiting for their pairing


@dataclass(frozen=True)
class SmootherParams(SensorFilterParams, IdentifyParams):
    lag_s: float = field(default=20.0, metadata={"unit": "s", "doc": "every estimate uses at least this much "
                                                 "later data (the smoother's time constant is ~8 s); the output "
                                                 "is this much behind the input", "min": 0.1, "max": 600.0})
    block_s: float = field(default=20.0, metadata={"unit": "s", "doc": "rows emitted per backward pass (each "
                                                   "sample is smoothed (lag + block) / block times)",
                                                   "min": 0.1, "max": 600.0})
    bias: str = field(default="states", metadata={"doc": "sensor-bias handling: 'states' (two random-walk bias "
                                                  "states, smoothed with the rest: the best in-band R^2 with and "
                                                  "without a 0.02 m/s^2 bias, e.g. P2 0.9915 against 0.9874 for "
                                                  "'highpass'), 'highpass' (2nd-order high-pass of the inputs at "
                                                  "highpass_hz) or 'none'",
                                                    "choices": ["highpass", "states", "none"]})


def _without(b: Batch, names: tuple[str, ...]) -> Batch:
    return b.select([c for c in b.columns if c not in names])


@dataclass(frozen=True)
class SmootherStageState:
    sckf: SckfState
    hp_zi: np.ndarray | None
    tail: Batch | None  # the last measurement_delay input rows (not yet paired with their measurement)
    pending: Batch | None  # filtered rows not yet emitted
    trace: SckfTrace | None  # their forward-pass posteriors
    held: Batch | None = None  # input rows waiting for the vehicle identification (identify_s)
    identified: Any = None  # the VehicleIdResult, once identification ran (None before; also when off)
    identify_done: bool = False


class Smoother(Stage):
    """Square-root cubature RTS smoother (offline quality) over a sliding window: output lags the input by lag_s.

    Input ``in`` (``road_estimate``) with ``acc_sprung``, ``acc_unsprung``, ``speed`` (and
    ``narx_gq`` when ``class_source`` is 'narx'). Output: the same rows, ``lag_s`` later,
    with ``smoother_elevation`` (m) and ``smoother_sigma`` (m) (topic ``/estimate/smoother``).

    The forward pass is the compiled SCKF with its traced posteriors
    (:func:`roadstream.kernels.sckf_numba.sckf_run_traced`); every ``block_s`` of rows, the
    backward pass (:func:`roadstream.kernels.smoother.srcks_smooth`) runs over the oldest
    ``lag_s + block_s`` rows, from the filtered posterior at the newest of them, and the oldest
    ``block_s`` rows leave. The windows are counted in samples, so the output does not depend
    on how the input was batched (chunked == one pass, bit for bit); at end of stream the
    rest is smoothed over what there is. With lag_s = 20 s the in-band R^2 is within ~0.001 of
    the whole-record smoother (tests/stages/test_smoother_stage.py), since the smoother's time
    constant is ~8 s (docs/RESULTS.md). Memory: (lag + block) of traced posteriors.

    Before any of it, the first ``identify_s`` of input are held and the car's parameter ratios
    identified from them (:func:`roadstream.kernels.vehicle_id.identify`: the suspension's
    ks/ms and cs/ms from the sprung mass's equation, kt/mu from the road's spectral shape); the
    whole record is then smoothed with the identified car when the fit is good, with the vehicle
    file's values for the ratios not significantly different from them.
    """

    Params = SmootherParams
    state_version = 2  # v2 added held, identified, identify_done: a v1 snapshot is not resumed (built fresh, reported)
    inputs = {"in": "road_estimate"}
    outputs = {"out": "road_estimate"}

    @classmethod
    def example_input(cls) -> Mapping[str, Batch]:
        return filter_example_input()

    @classmethod
    def example_params(cls) -> Mapping[str, Any]:
        return {"lag_s": 0.5, "block_s": 0.3}  # the 4 s example then exercises several backward passes

    def _init(self, state: SmootherStageState | None) -> None:
        p = self.params
        self.kp = sckf_params(self)
        self.L = max(1, int(round(p.lag_s * 100)))
        self.B = max(1, int(round(p.block_s * 100)))
        self.N_id = int(round(p.identify_s * 100))
        self.sos = input_highpass(p)
        if state is None:
            self.sckf, self.hp_zi, self.tail, self.pending, self.trace = sckf_init(self.kp), None, None, None, None
            self.held, self.identified, self.identify_done = None, None, self.N_id == 0
        else:
            self.sckf, self.hp_zi = state.sckf, None if state.hp_zi is None else state.hp_zi.copy()
            self.tail, self.pending, self.trace = state.tail, state.pending, state.trace
            self.held, self.identified, self.identify_done = state.held, state.identified, state.identify_done
            if self.identified is not None and self.identified.ok:
                self.kp = self._params_for(self.identified)

    def _snapshot(self) -> SmootherStageState:
        return SmootherStageState(self.sckf, None if self.hp_zi is None else self.hp_zi.copy(), self.tail,
                                  self.pending, self.trace, self.held, self.identified, self.identify_done)

    def _identify(self, rows: Batch) -> None:
        """Vehicle identification on ``rows`` (the first identify_s of input); the filter restarts with its car."""
        self.identify_done = True
        self.identified = identify_vehicle(self, rows["acc_sprung"], rows["acc_unsprung"], self.kp.vehicle)
        if self.identified is not None and self.identified.ok:
            self.kp = self._params_for(self.identified)
            self.sckf = sckf_init(self.kp)

    def _params_for(self, res: Any) -> Any:
        sigma = identified_sigma(self, res)
        return sckf_params(self, vehicle=res.vehicle, **({} if sigma is None else {"sigma_acc": (sigma, sigma)}))

    def _z(self, batch: Batch) -> np.ndarray:
        z, self.hp_zi = highpass_inputs(self.sos, self.hp_zi, batch)
        return z

    def _gq(self, rows: Batch) -> np.ndarray:
        if self.params.class_source == "narx" and "narx_gq" in rows:
            g = np.asarray(rows["narx_gq"], float)
            return np.where(np.isfinite(g) & (g > 0), g, self.kp.gq_nominal)
        return np.full(len(rows), self.kp.gq_nominal)

    def _forward(self, rows: Batch, z: np.ndarray) -> None:
        """Filter ``rows`` (state times) with their paired measurements ``z``; append to pending."""
        if len(rows) == 0:
            return
        v = np.asarray(rows["speed"], float)
        self.sckf, _, tr = sckf_run_traced(self.sckf, rows.t_ns, z, v, self.kp, self._gq(rows))
        self.pending = rows if self.pending is None else Batch.concat([self.pending, rows])
        self.trace = tr if self.trace is None else SckfTrace.concat([self.trace, tr])

    def _emit(self, final: bool) -> Batch | None:
        out = []
        while self.pending is not None and len(self.pending) and (final or len(self.pending) >= self.L + self.B):
            n = len(self.pending) if final else self.L + self.B
            k = n if final else self.B
            part = SckfTrace(**{f: getattr(self.trace, f)[:n] for f in SckfTrace.__dataclass_fields__})
            sm = srcks_smooth(part, self.kp)
            out.append(self.pending.slice(0, k).with_columns(smoother_elevation=sm.x[:k, 4],
                                                             smoother_sigma=sm.sigma_zr[:k]))
            rest = len(self.pending) - k
            self.pending = self.pending.slice(k, k + rest) if rest else None
            self.trace = SckfTrace(**{f: getattr(self.trace, f)[k:] for f in SckfTrace.__dataclass_fields__}) \
                if rest else None
        return Batch.concat(out) if out else None

    def _process_batch(self, batch: Batch) -> Batch | None:
        if len(batch) == 0:
            return None
        if not self.identify_done:  # hold the input until identify_s of it is there (counted in samples)
            self.held = batch if self.held is None else Batch.concat([self.held, batch])
            if len(self.held) < self.N_id:
                return None
            self._identify(self.held.slice(0, self.N_id))
            batch, self.held = self.held, None
        return self._filter(batch)

    def _filter(self, batch: Batch) -> Batch | None:
        z = self._z(batch)
        rows = batch.with_columns(**{_Z[0]: z[:, 0], _Z[1]: z[:, 1]})
        if self.tail is not None and len(self.tail):
            rows = Batch.concat([self.tail, rows.select(self.tail.columns)])
        d = self.params.measurement_delay
        n = max(0, len(rows) - d)
        zz = np.stack([rows[_Z[0]], rows[_Z[1]]], axis=1)
        self.tail = rows.slice(n, len(rows))
        self._forward(_without(rows.slice(0, n), _Z), zz[d:d + n])
        return self._emit(final=False)

    def _flush(self) -> dict[str, Batch]:
        first = None
        if self.held is not None and len(self.held):  # a recording shorter than identify_s: what there is
            if len(self.held) >= 1000:
                self._identify(self.held)
            self.identify_done = True
            first, self.held = self._filter(self.held), None
        if self.tail is not None and len(self.tail):  # no measurement will come for them: predict only
            self._forward(_without(self.tail, _Z), np.full((len(self.tail), 2), np.nan))
        self.tail = None
        out = self._emit(final=True)
        parts = [b for b in (first, out) if b is not None]
        return {"out": Batch.concat(parts)} if parts else {}
