"""PASCKF and SCKF stages: the square-root cubature Kalman filter on the nonlinear quarter car."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any, Mapping

import numpy as np

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage
from roadstream.kernels.elevation import ElevationState, elevation_init, integrated_elevation
from roadstream.kernels.input_hp import input_highpass_init, input_highpass_step, input_sos
from roadstream.kernels.pasckf import PasckfParams, pasckf_init, pasckf_run
from roadstream.kernels.road_model import class_gq
from roadstream.kernels.sckf import FLAG_REINIT, SckfParams, SckfState

from ._delay import delay_merge, flush_held


def highpass_inputs(sos: np.ndarray | None, zi: np.ndarray | None,
                    batch: Batch) -> tuple[np.ndarray, np.ndarray | None]:
    """The two accelerations (N, 2), high-passed by ``sos`` (None: as they are), and the filter state
    (sections, 2, 2): roadstream.kernels.input_hp on one lane (from rest; NaN stays NaN)."""
    z = np.stack([batch["acc_sprung"], batch["acc_unsprung"]], axis=1).astype(float)
    if sos is None:
        return z, zi
    lanes = input_highpass_init(sos, 1) if zi is None else np.asarray(zi, float).transpose(2, 0, 1)[None]
    zf, lanes = input_highpass_step(sos, lanes, z[:, None, :], np.array([z.shape[0]], np.int64))
    return zf[:, 0, :], np.ascontiguousarray(lanes[0].transpose(1, 2, 0))


def sckf_params(stage: Stage, **extra: Any) -> SckfParams:
    """The SckfParams of an SCKF-based stage: its SensorFilterParams, ``bias``, and the graph's vehicle
    (unless ``extra`` names one)."""
    p = stage.params
    kwargs: dict[str, Any] = dict(sigma_acc=(p.sigma_acc, p.sigma_acc), gq_nominal=class_gq(p.road_class),
                                  estimate_bias=p.bias == "states", max_gap_s=p.max_gap_s)
    kwargs.update(extra)
    if "vehicle" not in extra and stage.context.vehicle_params_path is not None:
        kwargs["vehicle"] = stage.context.vehicle_params()
    return SckfParams(**kwargs)


def input_highpass(p: Any) -> np.ndarray | None:
    """The input high-pass of ``bias: highpass`` (2nd order at highpass_hz, 100 Hz), else None."""
    return input_sos(p.bias, p.highpass_hz)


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
    """The vehicle-identification fields of the pasckf, narx and smoother stages."""

    identify_s: float = field(default=30.0, metadata={"unit": "s", "doc": "identify the car's whole force law "
                                                      "(ks_l, ks_n, cs_l, cs_a, cs_n per unit ms), kt/mu, ms/mu and "
                                                      "the sensors' noise (roadstream/kernels/vehicle_id.py) from "
                                                      "the first identify_s of accelerations, and go on with the "
                                                      "identified car where the fit is good (else the vehicle "
                                                      "file): pasckf and narx switch at that sample, smoother "
                                                      "smooths the whole record with it (its output starts this "
                                                      "much later). 0: the vehicle file as is (the sckf baseline "
                                                      "never identifies)", "min": 0.0, "max": 3600.0})
    identify_every_s: float = field(default=60.0, metadata={"unit": "s", "doc": "then re-identify every this often "
                                                            "on the last identify_window_s (a load change); the car "
                                                            "changes only when ks/ms, cs/ms or kt/mu moved "
                                                            "significantly (hysteresis). 0: once only",
                                                            "min": 0.0, "max": 86400.0})
    identify_window_s: float = field(default=60.0, metadata={"unit": "s", "doc": "the re-identification window",
                                                             "min": 10.0, "max": 3600.0})
    identify_apply_delay_s: float = field(default=3.0, metadata={
        "unit": "s", "doc": "an identification falling due at sample n runs on a background thread and its car "
                            "is taken into use at n + this (the same sample whatever the chunking, timing or "
                            "resume: the kernel waits for it, or computes it, there), so the ~0.3 s fit never "
                            "stalls the live tick; 0: computed in the tick and used from n on. The narx, pasckf "
                            "and smoother stages share one result per window (the smoother, which holds its "
                            "input for its one fit, does not delay)", "min": 0.0, "max": 60.0})
    identify_antialias_hz: float | None = field(default=40.0, metadata={
        "unit": "Hz", "doc": "the accelerometers' common 4th-order anti-alias corner, divided out of the tyre "
                             "fit (the emulator's 40 Hz); null: not corrected"})
    sigma_acc_auto: bool = field(default=True, metadata={"doc": "after identification, R uses the sensor noise "
                                                         "the identification measured (the sprung channel's "
                                                         "residual, bounded to 0.001-0.2 m/s^2) instead of "
                                                         "sigma_acc"})


SIGMA_AUTO_RANGE = (1e-3, 0.2)


def online_id_params(stage: Stage) -> Any:
    """The stage's OnlineIdParams (roadstream/kernels/online_id.py)."""
    from roadstream.kernels.online_id import OnlineIdParams

    p = stage.params
    return OnlineIdParams(first_s=p.identify_s, window_s=max(p.identify_window_s, p.identify_s),
                          every_s=p.identify_every_s, antialias_hz=p.identify_antialias_hz,
                          noise_sigma=None if p.sigma_acc_auto else getattr(p, "sigma_acc", None),
                          apply_delay_s=p.identify_apply_delay_s)


def report_identification(stage: Stage, sample: int, res: Any, accepted: bool) -> None:
    """Log one identification run of the online kernel."""
    where = f"stage {stage.stage_id!r}: vehicle identification at sample {sample}"
    if res is None:
        stage.log.warning("%s: no usable stretch of data (gaps) or the fit failed: the car in use stays", where)
    elif accepted:
        c = res.coefficients
        stage.log.info("%s: car in use now ks_l/ms %.2f, cs_l/ms %.3f, cs_a/ms %.3f, kt/mu %.0f, ms/mu %.2f, "
                       "damper %s, sensor sigma %.4f (kept from the file: %s)", where, c["ks_l/ms"], c["cs_l/ms"],
                       c["cs_a/ms"], c["kt/mu"], c["ms/mu"], res.damper_model, res.sensors["sigma_sprung"],
                       ", ".join(res.gated) or "nothing")
    elif not res.ok:
        stage.log.warning("%s: unreliable (%s): the car in use stays", where, "; ".join(res.notes))
    else:
        stage.log.debug("%s: no significant change: the car in use stays", where)


def identify_vehicle(stage: Stage, acc_sprung: np.ndarray, acc_unsprung: np.ndarray, nominal: Any) -> Any:
    """The stage's VehicleIdResult for these accelerations (None when they cannot be used); logged either way.
    Through the online kernel's memo: a window another stage identified (pasckf's first run) is not fitted twice."""
    from roadstream.kernels.online_id import identify_memo, usable_stretch
    from roadstream.kernels.vehicle_id import VehicleIdError

    p = stage.params
    acc = usable_stretch(np.stack([np.asarray(acc_sprung, float), np.asarray(acc_unsprung, float)], 1), 5)
    try:
        res = identify_memo(acc, 100.0, nominal, None if p.sigma_acc_auto else p.sigma_acc, p.identify_antialias_hz)
    except VehicleIdError as exc:
        stage.log.warning("stage %r: vehicle identification not possible on %.1f s (%s): the vehicle file stays",
                          stage.stage_id, len(acc_sprung) / 100.0, exc)
        return None
    report_identification(stage, len(acc_sprung), res, res.ok)
    return res


def identified_sigma(stage: Stage, res: Any) -> float | None:
    """The sensor sigma R should use after ``res`` (None: the stage's sigma_acc)."""
    if not stage.params.sigma_acc_auto or res is None:
        return None
    s = float(res.sensors.get("sigma_sprung", float("nan")))
    return float(np.clip(s, *SIGMA_AUTO_RANGE)) if np.isfinite(s) else None


# the identified car, on every row (NaN before the first identification); id_event = 1 where it changed
ID_COLUMNS = ("id_event", "id_ks_l_ms", "id_ks_n_ms", "id_cs_l_ms", "id_cs_a_ms", "id_cs_n_ms", "id_kt_mu",
              "id_ms_mu", "id_sigma_acc", "id_bias_sprung", "id_bias_unsprung", "id_r2", "id_curve",
              "id_kt_mu_used")  # the kt/mu the filters use: the fit's, or the file's where the fit was gated


def id_columns(res: Any, n: int, event_at: int | None) -> dict[str, np.ndarray]:
    vals = [np.nan] * (len(ID_COLUMNS) - 1) if res is None else [
        res.coefficients["ks_l/ms"], res.coefficients["ks_n/ms"], res.coefficients["cs_l/ms"],
        res.coefficients["cs_a/ms"], res.coefficients["cs_n/ms"], res.coefficients["kt/mu"],
        res.coefficients["ms/mu"], res.sensors["sigma_sprung"], res.sensors["bias_sprung"],
        res.sensors["bias_unsprung"], res.suspension_r2, float(res.damper_model == "curve"),
        res.vehicle.kt / res.vehicle.mu]
    ev = np.zeros(n)
    if event_at is not None and n:
        ev[event_at] = 1.0
    return {"id_event": ev, **{k: np.full(n, v) for k, v in zip(ID_COLUMNS[1:], vals, strict=True)}}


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
    filled: str = field(default="measured", metadata={
        "choices": ["measured", "inflate", "skip"],
        "doc": "accelerations the resampler interpolated across a short gap (its ``filled`` column): "
               "'measured' (used as they are), 'inflate' (used with R of that channel x filled_r_factor^2 "
               "for that step) or 'skip' (not used: predicted over, eta = inf); tools/gap_study.py "
               "measures them"})
    filled_r_factor: float = field(default=10.0, metadata={
        "min": 1.0, "max": 1e4,
        "doc": "'inflate': the sensor sigma of a filled sample is sigma_acc times this"})


@dataclass(frozen=True)
class FilterStageState:
    sckf: SckfState
    hp_zi: np.ndarray | None
    held: Batch | None
    el: ElevationState | None = None  # the 'integrated' elevation's state (roadstream.kernels.elevation)
    online: Any = None  # pasckf: the online identification's OnlineIdState (roadstream.kernels.online_id)
    event_pending: bool = False  # pasckf: a car taken into use after the last row: the next row flags it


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
        return base + (("eta", "converged", "gamma", "stroke_rate") + ID_COLUMNS if self.adaptive else ())

    def _init(self, state: FilterStageState | None) -> None:
        from roadstream.kernels.online_id import online_id_init

        p = self.params
        self.nominal = self.context.vehicle_params() if self.context.vehicle_params_path is not None else None
        self.kp = PasckfParams(sckf=sckf_params(self, lag=p.lag))
        self.delay = p.measurement_delay + p.lag
        self.sos = input_highpass(p)
        self.identifying = self.adaptive and p.identify_s > 0
        self.id_params = online_id_params(self) if self.identifying else None
        if state is None:
            self.sckf, self.hp_zi, self.held = pasckf_init(self.kp), None, None
            self.el = elevation_init(p.elevation_hp_hz)
            self.online = online_id_init(self.id_params) if self.identifying else None
            self.event_pending = False
        else:
            self.sckf, self.hp_zi, self.held = state.sckf, state.hp_zi, state.held
            self.el = state.el or elevation_init(p.elevation_hp_hz)
            self.online = state.online if self.identifying else None
            self.event_pending = bool(state.event_pending)
            if self.identifying and self.online is None:
                self.online = online_id_init(self.id_params)
            if self.online is not None and self.online.current is not None:
                self._use(self.online.current)
        self.sigma_acc_rms = float(np.sqrt(np.mean(np.square(self.kp.sckf.sigma_acc))))
        if self.online is None or self.online.current is None:
            self.in_use = None

    def _snapshot(self) -> FilterStageState:
        return FilterStageState(self.sckf, None if self.hp_zi is None else self.hp_zi.copy(), self.held, self.el,
                                self.online, self.event_pending)

    @property
    def identified(self) -> Any:
        """The VehicleIdResult of the latest car taken into use (None: the vehicle file)."""
        return None if self.online is None else self.online.current

    def _use(self, res: Any) -> None:
        """Filter on, from the filter's state, with the identified car (and its sensor noise)."""
        self.in_use = res  # the car the rows filtered from now on carry in their id_* columns
        extra: dict[str, Any] = {"vehicle": res.vehicle}
        sigma = identified_sigma(self, res)
        if sigma is not None:
            extra["sigma_acc"] = (sigma, sigma)
        self.kp = PasckfParams(sckf=sckf_params(self, lag=self.params.lag, **extra))
        self.sigma_acc_rms = float(np.sqrt(np.mean(np.square(self.kp.sckf.sigma_acc))))

    def _process_batch(self, batch: Batch) -> Batch | None:
        if len(batch) == 0:
            return None
        if not self.identifying:
            return self._filter(batch, None)
        from roadstream.kernels.online_id import online_id_step

        nominal = self.nominal if self.nominal is not None else self.kp.sckf.vehicle
        pending, self.event_pending = self.event_pending, False
        self.online, events = online_id_step(self.id_params, self.online, batch["acc_sprung"], batch["acc_unsprung"],
                                             nominal, filled=batch["filled"] if "filled" in batch else None)
        # the car changes at exactly the counted sample of each accepted run (chunking does not matter)
        parts, pos = [], 0
        if pending:  # the car taken into use after the previous batch's last row: this first row flags it
            parts.append(self._filter(batch.slice(0, 1), 0))
            pos = 1
        for off, res, accepted in events:
            report_identification(self, self.online.n - len(batch) + off, res, accepted)
            if not accepted:
                continue
            if off > pos:
                parts.append(self._filter(batch.slice(pos, off), None))
                pos = off
            self._use(res)
            if off < len(batch):
                parts.append(self._filter(batch.slice(pos, pos + 1), 0))
                pos += 1
            else:  # after this batch's last row: the next batch's first row carries the event
                self.event_pending = True
        if pos < len(batch):
            parts.append(self._filter(batch.slice(pos, len(batch)), None))
        parts = [b for b in parts if b is not None]
        return Batch.concat(parts) if parts else None

    def _inputs(self, batch: Batch) -> np.ndarray:
        z, self.hp_zi = highpass_inputs(self.sos, self.hp_zi, batch)
        return z

    def _run_filled(self, batch: Batch, z: np.ndarray, road_class: Any) -> tuple[SckfState, Any]:
        """pasckf_run over the batch, filled samples (the resampler's ``filled`` bit mask: 1 acc_sprung,
        2 acc_unsprung) treated as ``filled`` says: skipped (NaN: predicted over), or each run of them
        filtered with the inflated sigma of its channels (one call per run, the state carried over)."""
        mode = self.params.filled
        bits = batch["filled"].astype(np.int64) if "filled" in batch and mode != "measured" else None
        if bits is None or not bits.any():
            return pasckf_run(self.sckf, batch.t_ns, z, batch["speed"], road_class, self.kp)
        if mode == "skip":
            return pasckf_run(self.sckf, batch.t_ns, np.where(bits[:, None] > 0, np.nan, z), batch["speed"],
                              road_class, self.kp)
        from roadstream.kernels.pasckf import PasckfOutputs
        from roadstream.kernels.sckf import SckfOutputs

        state, parts = self.sckf, []
        cuts = np.flatnonzero(np.diff(bits)) + 1
        speed = np.broadcast_to(np.asarray(batch["speed"], float), (len(batch),))
        rc = road_class if isinstance(road_class, str) else np.broadcast_to(np.asarray(road_class, float),
                                                                             (len(batch),))
        for i0, i1 in zip(np.concatenate([[0], cuts]).tolist(), np.concatenate([cuts, [len(batch)]]).tolist(),
                          strict=True):
            kp = self.kp
            b = int(bits[i0])
            if b:
                f1, f2 = ((self.params.filled_r_factor if b & (1 << c) else 1.0) for c in range(2))
                sig = (kp.sckf.sigma_acc[0] * f1, kp.sckf.sigma_acc[1] * f2)
                kp = replace(kp, sckf=replace(kp.sckf, sigma_acc=sig))
            state, o = pasckf_run(state, batch.t_ns[i0:i1], z[i0:i1], speed[i0:i1],
                                  rc if isinstance(rc, str) else rc[i0:i1], kp)
            parts.append(o)
        sk = SckfOutputs(**{f.name: None if getattr(parts[0].sckf, f.name) is None else
                            np.concatenate([getattr(o.sckf, f.name) for o in parts])
                            for f in fields(SckfOutputs)})
        return state, PasckfOutputs(sk, *(np.concatenate([getattr(o, n) for o in parts])
                                          for n in ("gamma", "eta", "converged")))

    def _filter(self, batch: Batch, event_at: int | None) -> Batch | None:
        if len(batch) == 0:
            return None
        z = self._inputs(batch)
        if self.adaptive and self.params.class_source == "narx":
            road_class: Any = batch["narx_gq"] if "narx_gq" in batch else self.params.road_class
        else:
            road_class = self.params.road_class
        self.sckf, out = self._run_filled(batch, z, road_class)
        s = out.sckf
        lagged = getattr(s, "zr_lag", None)
        est = s.x[:, 4] if lagged is None or self.params.lag == 0 else lagged
        if self.params.elevation == "integrated" and self.params.lag == 0:
            self.el, est = integrated_elevation(self.el, batch.t_ns, s.x, (s.flags & FLAG_REINIT) != 0,
                                                self.params.elevation_hp_hz)
        sig = s.sigma_zr if lagged is None or self.params.lag == 0 else s.sigma_zr_lag
        new = {f"{self.prefix}_elevation": est, f"{self.prefix}_sigma": sig,
               # the sensor noise the filter assumes (rms of the two channels): the arbiter's fusion reads it
               f"{self.prefix}_sigma_acc": np.full(len(batch), self.sigma_acc_rms)}
        if self.adaptive:
            new.update(eta=out.eta, converged=out.converged.astype(float), gamma=out.gamma,
                       stroke_rate=s.x[:, 1] - s.x[:, 3], **id_columns(self.in_use, len(batch), event_at))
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
