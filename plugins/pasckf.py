"""PASCKF and SCKF stages: the square-root cubature Kalman filter on the nonlinear quarter car."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
from scipy.signal import butter

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage
from roadstream.kernels.elevation import ElevationState, elevation_init, integrated_elevation
from roadstream.kernels.pasckf import PasckfParams, pasckf_init, pasckf_run
from roadstream.kernels.road_model import class_gq
from roadstream.kernels.sckf import FLAG_REINIT, SckfParams, SckfState
from roadstream.kernels.sos import sosfilt_fast

from ._delay import delay_merge, flush_held


def highpass_inputs(sos: np.ndarray | None, zi: np.ndarray | None, batch: Batch) -> tuple[np.ndarray, np.ndarray | None]:
    """The two accelerations (N, 2), high-passed by ``sos`` (None: as they are), and the filter state.

    The filter starts from rest: the first sample is signal, not offset (starting in its steady
    state would subtract it for seconds and integrate into metres). NaN stays NaN (the filter
    skips what was not measured) and enters the high-pass as 0.
    """
    z = np.stack([batch["acc_sprung"], batch["acc_unsprung"]], axis=1).astype(float)
    if sos is None:
        return z, zi
    if zi is None:
        zi = np.zeros((sos.shape[0], 2, 2))
    bad = ~np.isfinite(z)
    zf, zi = sosfilt_fast(sos, np.where(bad, 0.0, z), zi)
    zf[bad] = np.nan
    return zf, zi


def sckf_params(stage: Stage, **extra: Any) -> SckfParams:
    """The SckfParams of an SCKF-based stage: its SensorFilterParams, ``bias``, and the graph's vehicle
    (unless ``extra`` names one)."""
    p = stage.params
    kwargs: dict[str, Any] = dict(sigma_acc=(p.sigma_acc, p.sigma_acc), gq_nominal=class_gq(p.road_class),
                                  estimate_bias=p.bias == "states", max_gap_s=p.max_gap_s, **extra)
    if "vehicle" not in extra and stage.context.vehicle_params_path is not None:
        kwargs["vehicle"] = stage.context.vehicle_params()
    return SckfParams(**kwargs)


def input_highpass(p: Any) -> np.ndarray | None:
    """The input high-pass of ``bias: highpass`` (2nd order at highpass_hz, 100 Hz), else None."""
    return butter(2, p.highpass_hz, btype="highpass", fs=100.0, output="sos") if p.bias == "highpass" else None


def filter_example_input() -> Mapping[str, Batch]:
    """4 s of the P2 drive with a NARX class column: the example input of the SCKF-based stages."""
    from roadstream.scenarios import get_scenario, simulate

    d = simulate(get_scenario("P2"), seed=5, duration_s=4.0)
    n = d.t_ns.size
    return {"in": Batch(d.t_ns, {"acc_sprung": d.suspension["acc_sprung"],
                                 "acc_unsprung": d.suspension["acc_unsprung"], "speed": d.truth["speed"],
                                 "gap": np.zeros(n), "narx_gq": np.full(n, 64e-6)})}


@dataclass(frozen=True)
class SensorFilterParams:
    """The fields the SCKF-based stages share (pasckf, sckf, smoother)."""

    sigma_acc: float = field(default=0.03, metadata={"unit": "m/s^2", "doc": "accelerometer noise sigma: "
                                                     "R = sigma^2 I (paper sensors 0.001, realistic 0.03)",
                                                     "min": 1e-6})
    class_source: str = field(default="narx", metadata={"doc": "where the road class that scales Q comes from: "
                                                        "'narx' (the narx_gq column) or 'fixed'",
                                                        "choices": ["narx", "fixed"]})
    road_class: str = field(default="C", metadata={"doc": "the class of Q when class_source is 'fixed' (and the "
                                                   "nominal class gamma = 1)", "choices": list("ABCDEFGH")})
    highpass_hz: float = field(default=0.02, metadata={"unit": "Hz", "doc": "input high-pass corner", "min": 1e-4,
                                                       "max": 5.0})
    measurement_delay: int = field(default=1, metadata={"unit": "samples", "doc": "the sensors' anti-alias delay: "
                                                        "sample k+1 is paired with the state at k", "min": 0,
                                                        "max": 10})
    max_gap_s: float = field(default=1.0, metadata={"unit": "s", "doc": "longer gaps re-initialise the filter",
                                                    "min": 0.02})


@dataclass(frozen=True)
class IdentifyParams:
    """The vehicle-identification fields of the pasckf and smoother stages."""

    identify_s: float = field(default=30.0, metadata={"unit": "s", "doc": "identify the car's suspension and tyre "
                                                      "ratios (ks/ms, cs/ms, kt/mu: roadstream/kernels/vehicle_id.py) "
                                                      "from the first identify_s of accelerations and go on with the "
                                                      "identified car where the fit is good (else the vehicle file): "
                                                      "pasckf switches at that sample, smoother smooths the whole "
                                                      "record with it (its output starts this much later). 0: the "
                                                      "vehicle file as is (the sckf baseline never identifies). P4, a car 20 % heavier than its file: "
                                                      "smoother in-band R^2 0.957 -> 0.995", "min": 0.0, "max": 3600.0})
    identify_antialias_hz: float | None = field(default=40.0, metadata={
        "unit": "Hz", "doc": "the accelerometers' common 4th-order anti-alias corner, divided out of the tyre "
                             "fit (the emulator's 40 Hz); null: not corrected"})


def identify_vehicle(stage: Stage, acc_sprung: np.ndarray, acc_unsprung: np.ndarray, nominal: Any) -> Any:
    """The stage's VehicleIdResult for these accelerations (None when they cannot be used); logged either way."""
    from roadstream.kernels.vehicle_id import VehicleIdError, identify

    p = stage.params
    try:
        res = identify(np.asarray(acc_sprung, float), np.asarray(acc_unsprung, float), 100.0, nominal,
                       noise_sigma=p.sigma_acc, antialias_hz=p.identify_antialias_hz)
    except VehicleIdError as exc:
        stage.log.warning("stage %r: vehicle identification not possible on %.1f s (%s): the vehicle file stays",
                          stage.stage_id, len(acc_sprung) / 100.0, exc)
        return None
    if res.ok:
        stage.log.info("stage %r: vehicle identified on %.0f s: %s (kept from the file: %s)", stage.stage_id,
                       res.duration_s, ", ".join(f"{k} x{v:.3f}" for k, v in res.scales.items() if k != "mu"),
                       ", ".join(res.gated) or "nothing")
    else:
        stage.log.warning("stage %r: vehicle identification unreliable (%s): the vehicle file stays",
                          stage.stage_id, "; ".join(res.notes))
    return res


@dataclass(frozen=True)
class FilterParams(SensorFilterParams, IdentifyParams):
    bias: str = field(default="highpass", metadata={"doc": "sensor-bias handling: 'highpass' (2nd-order high-pass "
                                                    "of the inputs at highpass_hz), 'states' (two random-walk bias "
                                                    "states in the filter) or 'none'",
                                                    "choices": ["highpass", "states", "none"]})
    lag: int = field(default=0, metadata={"unit": "samples", "doc": "fixed-lag smoothing: the estimate of each "
                                          "sample uses this many later samples (0 = causal filter)", "min": 0,
                                          "max": 50})
    elevation: str = field(default="integrated", metadata={"doc": "the elevation output: 'integrated' (the "
                                                           "filter's zr plus the high-passed difference between "
                                                           "the integral of its wheel velocity and its wheel "
                                                           "position: in-band gain ~1) or 'posterior' (the "
                                                           "posterior zr itself: in-band gain ~0.7, see "
                                                           "Pasckf)", "choices": ["integrated", "posterior"]})
    elevation_hp_hz: float = field(default=0.05, metadata={"unit": "Hz", "doc": "corner of the 2nd-order "
                                                           "high-pass of the 'integrated' correction (below it "
                                                           "the output is the posterior zr)", "min": 1e-4,
                                                           "max": 5.0})


@dataclass(frozen=True)
class FilterStageState:
    sckf: SckfState
    hp_zi: np.ndarray | None
    held: Batch | None
    el: ElevationState | None = None  # the 'integrated' elevation's state (roadstream.kernels.elevation)
    id_acc: np.ndarray | None = None  # pasckf: the accelerations kept for the identification (n, 2)
    identified: Any = None  # pasckf: the VehicleIdResult once identification ran
    identify_done: bool = True


class Pasckf(Stage):
    """Process-noise-adaptive square-root cubature Kalman filter (Qian et al. 2024, Eq. 16-28).

    Input ``in`` (``road_estimate``): acc_sprung, acc_unsprung, speed, and with
    ``class_source: narx`` the NARX's ``narx_gq`` (which sets gamma = Gd(class)/Gd(nominal),
    one factor of the correlated Q). Output adds ``pasckf_elevation`` (zr, m), ``pasckf_sigma``
    (its posterior sigma, m), ``eta`` (Eq. 28), ``converged`` (the NIS detector, 0/1),
    ``gamma`` and ``stroke_rate`` (zs' - zu', m/s, for the Eq. 2 IRI). The vehicle parameters
    come from the graph's vehicle file. Rows are held back ``measurement_delay + lag``
    samples so that every emitted row carries the estimate of its own instant.

    Elevation output (``elevation``). The posterior zr is the causal MMSE estimate of the
    absolute elevation; the accelerations do not see a common ramp of the car and the road
    (zs = zu = zr = c + u t), which only the road's Ornstein-Uhlenbeck prior holds, and the
    filter re-hedges that level at every update: the in-band (0.5-30 m) posterior is the true
    road times ~0.69, flat over the band, even on data drawn from the filter's own model (NIS 2).
    Its wheel velocity zu' carries no such shrinkage (in-band gain 1.00), and its tyre
    deflection zr - zu is exact. 'integrated' (default) outputs

        zr_out = zr + HP(D),  D_k = int_0^t_k zu' dt - zu_k   (trapezoid, 2nd-order HP at elevation_hp_hz)

    i.e. the integral of zu' plus the tyre deflection in band, the posterior zr below the
    corner (:mod:`roadstream.kernels.elevation`). D restarts at 0 where the filter
    re-initialises. With ``lag`` > 0 the output is the fixed-lag zr (the posterior mode).
    """

    Params = FilterParams
    inputs = {"in": "road_estimate"}
    outputs = {"out": "road_estimate"}
    prefix = "pasckf"
    adaptive = True

    @classmethod
    def example_input(cls) -> Mapping[str, Batch]:
        return filter_example_input()

    def _new_names(self) -> tuple[str, ...]:
        base = (f"{self.prefix}_elevation", f"{self.prefix}_sigma", f"{self.prefix}_sigma_acc")
        return base + (("eta", "converged", "gamma", "stroke_rate") if self.adaptive else ())

    def _init(self, state: FilterStageState | None) -> None:
        p = self.params
        self.kp = PasckfParams(sckf=sckf_params(self, lag=p.lag))
        self.delay = p.measurement_delay + p.lag
        self.sigma_acc_rms = float(np.sqrt(np.mean(np.square(self.kp.sckf.sigma_acc))))
        self.sos = input_highpass(p)
        self.N_id = int(round(p.identify_s * 100)) if self.adaptive else 0
        if state is None:
            self.sckf, self.hp_zi, self.held = pasckf_init(self.kp), None, None
            self.el = elevation_init(p.elevation_hp_hz)
            self.id_acc, self.identified, self.identify_done = None, None, self.N_id == 0
        else:
            self.sckf, self.hp_zi, self.held = state.sckf, state.hp_zi, state.held
            self.el = getattr(state, "el", None) or elevation_init(p.elevation_hp_hz)
            self.id_acc, self.identified = getattr(state, "id_acc", None), getattr(state, "identified", None)
            self.identify_done = bool(getattr(state, "identify_done", True)) or self.N_id == 0
            if self.identified is not None and self.identified.ok:
                self.kp = PasckfParams(sckf=sckf_params(self, lag=p.lag, vehicle=self.identified.vehicle))

    def _snapshot(self) -> FilterStageState:
        return FilterStageState(self.sckf, None if self.hp_zi is None else self.hp_zi.copy(), self.held, self.el,
                                None if self.id_acc is None else self.id_acc.copy(), self.identified,
                                self.identify_done)

    def _identify(self) -> None:
        """The car from the first identify_s of accelerations; the filter goes on, from its state, with it."""
        acc, self.id_acc, self.identify_done = self.id_acc, None, True
        assert acc is not None
        self.identified = identify_vehicle(self, acc[:, 0], acc[:, 1], self.kp.sckf.vehicle)
        if self.identified is not None and self.identified.ok:
            self.kp = PasckfParams(sckf=sckf_params(self, lag=self.params.lag, vehicle=self.identified.vehicle))

    def _inputs(self, batch: Batch) -> np.ndarray:
        z, self.hp_zi = highpass_inputs(self.sos, self.hp_zi, batch)
        return z

    def _process_batch(self, batch: Batch) -> Batch | None:
        if len(batch) == 0:
            return None
        if self.identify_done:
            return self._filter(batch)
        # collect the accelerations; the car changes at exactly sample N_id (counted, so chunking does not matter)
        have = 0 if self.id_acc is None else len(self.id_acc)
        k = min(len(batch), self.N_id - have)
        acc = np.stack([batch["acc_sprung"][:k], batch["acc_unsprung"][:k]], axis=1)
        self.id_acc = acc if self.id_acc is None else np.concatenate([self.id_acc, acc])
        if len(self.id_acc) < self.N_id:
            return self._filter(batch)
        first = self._filter(batch.slice(0, k))
        self._identify()
        rest = self._filter(batch.slice(k, len(batch))) if k < len(batch) else None
        parts = [b for b in (first, rest) if b is not None]
        return Batch.concat(parts) if parts else None

    def _filter(self, batch: Batch) -> Batch | None:
        if len(batch) == 0:
            return None
        z = self._inputs(batch)
        if self.adaptive and self.params.class_source == "narx":
            road_class: Any = batch["narx_gq"] if "narx_gq" in batch else self.params.road_class
        else:
            road_class = self.params.road_class
        self.sckf, out = pasckf_run(self.sckf, batch.t_ns, z, batch["speed"], road_class, self.kp)
        s = out.sckf
        lagged = getattr(s, "zr_lag", None)
        est = s.x[:, 4] if lagged is None or self.params.lag == 0 else lagged
        if self.params.elevation == "integrated" and self.params.lag == 0:
            self.el, est = integrated_elevation(self.el, batch.t_ns, s.x, (s.flags & FLAG_REINIT) != 0,
                                                self.params.elevation_hp_hz)
        sig = s.sigma_zr if lagged is None or self.params.lag == 0 else getattr(s, "sigma_zr_lag")
        new = {f"{self.prefix}_elevation": est, f"{self.prefix}_sigma": sig,
               # the sensor noise the filter assumes (rms of the two channels): the arbiter's fusion reads it
               f"{self.prefix}_sigma_acc": np.full(len(batch), self.sigma_acc_rms)}
        if self.adaptive:
            new.update(eta=out.eta, converged=out.converged.astype(float), gamma=out.gamma,
                       stroke_rate=s.x[:, 1] - s.x[:, 3])
        self.held, res = delay_merge(self.held, batch, new, self.delay)
        return res if len(res) else None

    def _flush(self) -> dict[str, Batch]:
        out = flush_held(self.held, self._new_names())
        self.held = None
        return {} if out is None else {"out": out}


class Sckf(Pasckf):
    """The constant-Q square-root cubature Kalman filter (the paper's SCKF baseline, Eq. 16-25).

    As :class:`Pasckf` with the process noise fixed at the class ``road_class``; outputs
    ``sckf_elevation`` and ``sckf_sigma``.
    """

    prefix = "sckf"
    adaptive = False

    @classmethod
    def example_params(cls) -> Mapping[str, Any]:
        return {"class_source": "fixed"}
