"""Plausibility checks on decoded streams: stuck sensors, implausible magnitudes (flagged, never changed)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core.batch import Batch
from .fields import G0
from .issues import IssueKind, IssueLog

__all__ = ["CheckConfig", "StreamChecker"]

@dataclass(frozen=True)
class CheckConfig:
    """Thresholds of the plausibility checks (:class:`StreamChecker`)."""

    frozen_samples: int = 3  # equal timestamps in a row that make a frozen clock
    stuck_samples: int = 50  # exact repeats of an accelerometer / deflection value that make a stuck sensor
    window_samples: int = 1000  # suspension samples per unit check (10 s at 100 Hz)
    acc_limit: float = 50 * G0  # |acceleration| above this, m/s^2, is implausible
    speed_limit: float = 100.0  # m/s
    coherence_band_hz: tuple[float, float] = (0.5, 4.0)


class StreamChecker:
    """Timestamp, stuck-sensor and magnitude checks over a stream of channel batches.

    State is carried from chunk to chunk, so checking in chunks finds what checking the
    whole would. Returns the batch with out-of-order, duplicate and frozen-time samples
    dropped (each channel strictly increasing in time); values are never changed.

    Unit check (suspension, per window of ``window_samples``): the suspension kinematics
    say ``acc_sprung - acc_unsprung = d^2(deflection)/dt^2``. The least-squares ratio
    ``k`` of the two sides in the ``coherence_band_hz`` band (FFT) is 1 for consistent
    units, 1/9.81 when the accelerations are in g. Without deflection only a mean near
    +-9.81 (gravity not removed) or +-1 (g with gravity) can be flagged.
    """

    _STUCK_COLUMNS = ("acc_sprung", "acc_unsprung", "deflection")

    def __init__(self, issues: IssueLog, config: CheckConfig | None = None) -> None:
        self.issues = issues
        self.config = config or CheckConfig()
        self._last_t: dict[str, int] = {}
        self._eq_run: dict[str, int] = {}
        self._stuck: dict[tuple[str, str], tuple[float, int, int]] = {}  # (value, run length, run start t)
        self._window: list[Batch] = []
        self._window_n = 0

    def check(self, channel: str, batch: Batch) -> Batch:
        if len(batch) == 0:
            return batch
        batch = self._check_times(channel, batch)
        if len(batch) == 0:  # every sample was late: nothing left to check
            return batch
        for col in self._STUCK_COLUMNS:
            if col in batch.data:
                self._check_stuck(channel, col, batch)
        self._check_magnitude(channel, batch)
        return batch

    def finish(self) -> None:
        """Run the unit check on the last, partial window (if it holds at least 2 s at 100 Hz)."""
        if self._window_n >= 200:
            self._unit_check(Batch.concat(self._window))
        self._window, self._window_n = [], 0

    # -- timestamps -------------------------------------------------------------------------
    def _check_times(self, channel: str, batch: Batch) -> Batch:
        t = batch.t_ns
        last = self._last_t.get(channel)
        ahead = np.maximum.accumulate(t)
        prev = np.empty_like(t)
        prev[1:] = ahead[:-1]
        prev[0] = t[0] - 1 if last is None else last
        if last is not None:
            prev = np.maximum(prev, last)
        keep = t > prev
        if keep.all():
            self._last_t[channel] = int(t[-1])
            self._eq_run[channel] = 1
            return batch
        run = self._eq_run.get(channel, 1)
        for i in range(t.size):
            if keep[i]:
                run = 1
                continue
            ti, pi = int(t[i]), int(prev[i])
            if ti < pi:
                self.issues.add(IssueKind.OUT_OF_ORDER, f"{channel}: sample at t={ti} ns is {(pi - ti) / 1e6:.3f} ms "
                                f"before the previous one (t={pi} ns): dropped", channel=channel, t_ns=ti)
            else:
                run += 1
                self.issues.add(IssueKind.DUPLICATE_TIME, f"{channel}: duplicate timestamp t={ti} ns: later "
                                "sample dropped", channel=channel, t_ns=ti)
                if run == self.config.frozen_samples:
                    self.issues.add(IssueKind.FROZEN_TIME, f"{channel}: clock frozen at t={ti} ns "
                                    f"({run} samples with the same time)", channel=channel, t_ns=ti)
        self._eq_run[channel] = run
        self._last_t[channel] = max(int(ahead[-1]), last if last is not None else int(ahead[-1]))
        idx = np.flatnonzero(keep)
        return Batch(t[idx], {k: v[idx] for k, v in batch.data.items()}, batch.meta)

    # -- stuck sensor -----------------------------------------------------------------------
    def _check_stuck(self, channel: str, col: str, batch: Batch) -> None:
        v = batch.data[col]
        n = v.size
        value, run, start_t = self._stuck.get((channel, col), (math.nan, 0, 0))
        prev = np.empty_like(v)
        prev[0] = value
        prev[1:] = v[:-1]
        same = v == prev  # NaN breaks a run
        idx = np.arange(n)
        last_break = np.maximum.accumulate(np.where(same, -1, idx))
        runs = np.where(last_break < 0, run + idx + 1, idx - last_break + 1)
        starts = np.where(last_break < 0, -1, last_break)
        limit = self.config.stuck_samples
        for i in np.flatnonzero(runs == limit):
            t0 = start_t if starts[i] < 0 else int(batch.t_ns[starts[i]])
            self.issues.add(IssueKind.STUCK_SENSOR, f"{channel}.{col}: value {float(v[i])!r} repeated exactly "
                            f"{limit} times from t={t0} ns: sensor stuck?", channel=channel, t_ns=t0)
        last_start = start_t if starts[-1] < 0 else int(batch.t_ns[starts[-1]])
        self._stuck[(channel, col)] = (float(v[-1]), int(runs[-1]), last_start)

    # -- magnitudes and units ---------------------------------------------------------------
    def _check_magnitude(self, channel: str, batch: Batch) -> None:
        cfg = self.config
        if channel == "suspension":
            for col in ("acc_sprung", "acc_unsprung"):
                big = np.abs(batch.data[col]) > cfg.acc_limit
                if big.any():
                    i = int(np.argmax(big))
                    self.issues.add(IssueKind.IMPLAUSIBLE, f"suspension.{col}: {int(big.sum())} samples above "
                                    f"{cfg.acc_limit:.0f} m/s^2 (first {float(batch.data[col][i])!r} at "
                                    f"t={int(batch.t_ns[i])} ns): wrong unit (mm/s^2, raw counts)?",
                                    channel=channel, t_ns=int(batch.t_ns[i]))
            self._window.append(batch)
            self._window_n += len(batch)
            if self._window_n >= cfg.window_samples:
                whole = Batch.concat(self._window)
                w = cfg.window_samples
                self._unit_check(whole.slice(0, w))
                rest = whole.slice(w, len(whole))
                self._window, self._window_n = ([rest], len(rest)) if len(rest) else ([], 0)
        elif channel == "speed":
            s = batch.data["speed"]
            bad = (s > cfg.speed_limit) | (s < 0)
            if bad.any():
                i = int(np.argmax(bad))
                self.issues.add(IssueKind.IMPLAUSIBLE, f"speed: {int(bad.sum())} samples outside 0..{cfg.speed_limit:g}"
                                f" m/s (first {float(s[i])!r} at t={int(batch.t_ns[i])} ns): km/h declared as m/s?",
                                channel=channel, t_ns=int(batch.t_ns[i]))
        elif channel == "gps":
            lat, lon = batch.data["latitude"], batch.data["longitude"]
            bad = (np.abs(lat) > 90) | (np.abs(lon) > 180)
            if bad.any():
                i = int(np.argmax(bad))
                self.issues.add(IssueKind.IMPLAUSIBLE, f"gps: {int(bad.sum())} fixes outside +-90/+-180 deg "
                                f"(first {float(lat[i])!r}, {float(lon[i])!r}): radians or 1e-7 deg raw?",
                                channel=channel, t_ns=int(batch.t_ns[i]))

    def _unit_check(self, w: Batch) -> None:
        t0 = int(w.t_ns[0])
        span = f"{t0}..{int(w.t_ns[-1])} ns"
        a_s, a_u = w.data["acc_sprung"], w.data["acc_unsprung"]
        for name, a in (("acc_sprung", a_s), ("acc_unsprung", a_u)):
            fin = a[np.isfinite(a)]
            if fin.size < 10:
                continue
            mean, std = float(fin.mean()), float(fin.std())
            if 7.8 < abs(mean) < 11.8:
                self.issues.add(IssueKind.IMPLAUSIBLE, f"suspension.{name}: mean {mean:.2f} m/s^2 over {span}: "
                                "gravity not removed? (the contract wants it removed: offset -9.80665)",
                                channel="suspension", t_ns=t0)
            elif 0.8 < abs(mean) < 1.2 and std < 0.5:
                self.issues.add(IssueKind.IMPLAUSIBLE, f"suspension.{name}: mean {mean:.3f}, std {std:.3f} over "
                                f"{span}: looks like g with gravity included, m/s^2 declared",
                                channel="suspension", t_ns=t0)
        k = _kinematic_ratio(w, self.config.coherence_band_hz)
        if k is not None and not (0.5 < k < 2.0):
            hint = (" accelerations look like g where m/s^2 is declared (scale 9.80665)" if 0.05 < k < 0.2 else
                    " deflection in mm where m is declared?" if 5e-4 < k < 2e-3 else " units inconsistent")
            self.issues.add(IssueKind.IMPLAUSIBLE, f"suspension: acc_sprung - acc_unsprung = {k:.3f} x "
                            f"d^2(deflection)/dt^2 over {span} (1.0 expected):{hint}", channel="suspension", t_ns=t0)


def _kinematic_ratio(w: Batch, band: tuple[float, float]) -> float | None:
    """Least-squares k in ``A(f) = k * (-(2 pi f)^2 D(f))`` over ``band``; None if not measurable."""
    a = w.data["acc_sprung"] - w.data["acc_unsprung"]
    d = w.data["deflection"]
    ok = np.isfinite(a) & np.isfinite(d)
    if ok.sum() < 0.9 * a.size or a.size < 200:
        return None
    dt = np.median(np.diff(w.t_ns)) / 1e9
    if not dt > 0:
        return None
    a = np.where(ok, a, 0.0) - a[ok].mean()
    d = np.where(ok, d, 0.0) - d[ok].mean()
    f = np.fft.rfftfreq(a.size, dt)
    m = (f > band[0]) & (f < band[1])
    if m.sum() < 5:
        return None
    A, P = np.fft.rfft(a)[m], -((2 * np.pi * f[m]) ** 2) * np.fft.rfft(d)[m]
    den = float(np.sum(np.abs(P) ** 2))
    if den <= 1e-12 * a.size:
        return None
    return float(np.sum((A * np.conj(P)).real) / den)
