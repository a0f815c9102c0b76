"""Resampler: asynchronous sensor channels onto the 100 Hz estimation grid."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
from scipy.signal import butter, sosfilt, sosfilt_zi

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage
from roadstream.kernels.gap_fill import fill_nan_runs, interp_across

NS = 1_000_000_000
SUSP = ("acc_sprung", "acc_unsprung", "deflection")
FILL_BITS = {"acc_sprung": 1.0, "acc_unsprung": 2.0}  # the ``filled`` column: which accelerations were filled


@dataclass(frozen=True)
class ResamplerParams:
    rate_hz: float = field(default=100.0, metadata={"unit": "Hz", "doc": "output grid rate", "min": 1.0,
                                                    "max": 10000.0})
    gap_s: float = field(default=0.1, metadata={"unit": "s", "doc": "a suspension gap longer than this is "
                                                "flagged (gap = 1 on the first sample after it)", "min": 0.0})
    antialias_hz: float = field(default=40.0, metadata={"unit": "Hz", "doc": "low-pass applied when the input is "
                                                        "faster than 1.5 x the grid rate", "min": 1.0})
    gps_timeout_s: float = field(default=2.0, metadata={"unit": "s", "doc": "stop waiting for GPS when it lags the "
                                                        "suspension by more than this (0 = never wait: the last "
                                                        "fix is held; for low-latency live graphs)", "min": 0.0})
    speed_timeout_s: float = field(default=1.0, metadata={"unit": "s", "doc": "stop waiting for speed when it lags "
                                                          "by more than this (the last speed is held)", "min": 0.0})
    max_gap_s: float = field(default=10.0, metadata={"unit": "s", "doc": "a suspension gap longer than this "
                                                     "restarts the grid after it (its grid points are never built: "
                                                     "a gap of days would be 1e8 points); flagged as a gap "
                                                     "(gap = 1, issues long_gaps), the distance integrates the "
                                                     "speed samples across it", "min": 0.01})
    fill_samples: int = field(default=5, metadata={
        "unit": "samples", "min": 0, "max": 50,
        "doc": "short gaps of the suspension are filled: a run of at most this many null (NaN) values of a "
               "channel, and a time gap of at most this many missing samples, interpolated (Lagrange, "
               "fill_points each side: roadstream/kernels/gap_fill.py) and flagged in ``filled``; 0: never "
               "(NaN stays NaN, time gaps linear)"})
    fill_points: int = field(default=3, metadata={
        "unit": "samples", "min": 1, "max": 8,
        "doc": "samples used on each side of a filled gap (1: linear, 2: cubic, 3: 6-point Lagrange)"})
    interp_points: int = field(default=3, metadata={
        "unit": "samples", "min": 1, "max": 4,
        "doc": "the suspension is interpolated onto the grid from this many samples each side (Lagrange: 3 is "
               "6-point, which keeps 0.985 of a 20 Hz wheel-hop component half a sample off the grid, where "
               "1, linear, keeps 0.81 and costs 4-5 % of IRI at 80 km/h); linear where the stencil is not "
               "regular (a time gap) or not finite"})
    reorder_s: float = field(default=0.05, metadata={
        "unit": "s", "min": 0.0, "max": 10.0,
        "doc": "reorder window: a grid point is emitted once the suspension is this far past it, so a sample "
               "up to about reorder_s - 1 sample period late is merged in place instead of dropped as late "
               "(the latency this adds); 0: emit as soon as possible"})


@dataclass(frozen=True)
class ResamplerState:
    pending: dict[str, tuple[np.ndarray, dict[str, np.ndarray]]]  # per port: samples not yet consumed
    next_k: int | None  # next grid index (grid time = k / rate)
    cut_ns: int | None  # last emitted grid time: older samples are late
    distance: float
    prev_speed: float | None
    seen_gps: bool
    fast_input: bool | None
    zi: np.ndarray | None  # anti-alias filter state (fast input only)
    counters: dict[str, int]
    aa_hold: np.ndarray | None = None  # fast input: the last finite value of each acceleration (NaN held)
    in_gap: bool = False  # the last grid point built lay inside a gap: the next one emitted is flagged


def _copy_pending(p: dict) -> dict:
    return {k: (v[0].copy(), {c: a.copy() for c, a in v[1].items()}) for k, v in p.items()}


class Resampler(Stage):
    """Aligns suspension (100 Hz or faster), speed (50 Hz) and GPS (10 Hz) onto one 100 Hz grid.

    Inputs ``suspension``, ``speed`` (required) and ``gps`` (optional) may jitter, repeat
    and arrive out of order: samples are sorted, exact duplicates dropped, samples at or
    before what was already emitted dropped as late, all counted (``issues``, also in the snapshot).
    Suspension faster than 1.5 x the grid rate is low-passed (4th-order Butterworth at
    ``antialias_hz``) before interpolation. A grid point is emitted once every channel has
    data at or past it (speed and GPS are waited for up to their timeouts, then held), so
    the output does not depend on how the input was batched (for input in time order; a sample
    late by less than ``reorder_s`` is merged in place). Short gaps (``fill_samples``: runs of
    null values, missing samples) are interpolated from ``fill_points`` samples each side and
    flagged in ``filled``; gaps in the suspension longer than ``gap_s`` are not filled: the first
    sample after one has ``gap = 1``, which resets the estimators downstream.

    Output ``out`` (port type ``road_estimate``, no estimate columns yet): acc_sprung, acc_unsprung, deflection (NaN if
    absent), speed (m/s), distance (m, integrated speed), latitude, longitude (deg, NaN
    before the first fix), gap (0/1), filled (a bit mask: 1 acc_sprung, 2 acc_unsprung at this grid
    point was interpolated across a gap, not from its two neighbouring samples; 0 measured).

    >>> r = Resampler()
    >>> t = np.arange(0, 30) * 10_000_000 + 3_000_000  # 100 Hz, 3 ms off the grid
    >>> out = r.process({"suspension": Batch(t, {"acc_sprung": np.ones(30), "acc_unsprung": np.zeros(30)}),
    ...                  "speed": Batch(t[::2], {"speed": np.full(15, 10.0)})})["out"]
    >>> out.t_ns[:2].tolist(), float(out["speed"][0])
    ([10000000, 20000000], 10.0)
    """

    Params = ResamplerParams
    state_version = 2  # v2: the NaN hold, the gap flag and the reorder/fill pending rows; a v1 snapshot is built fresh
    inputs = {"suspension": "suspension", "speed": "speed", "gps": "gps"}
    outputs = {"out": "road_estimate"}
    optional_inputs = frozenset({"gps"})

    @classmethod
    def example_input(cls) -> Mapping[str, Batch]:
        from roadstream.scenarios import get_scenario, simulate

        d = simulate(get_scenario("P2"), seed=7, duration_s=3.0)
        return {"suspension": Batch(d.t_ns, dict(d.suspension)), "speed": Batch(d.speed_t_ns, {"speed": d.speed}),
                "gps": Batch(d.gps_t_ns, dict(d.gps))}

    def _init(self, state: ResamplerState | None) -> None:
        if state is None:
            state = ResamplerState({}, None, None, 0.0, None, False, None, None,
                                   {"duplicates": 0, "late": 0, "out_of_order": 0, "gaps": 0, "filled": 0})
        self.pending = _copy_pending(state.pending)
        self.next_k, self.cut_ns = state.next_k, state.cut_ns
        self.distance, self.prev_speed = state.distance, state.prev_speed
        self.seen_gps, self.fast_input = state.seen_gps, state.fast_input
        self.zi = None if state.zi is None else state.zi.copy()
        self.issues = dict(state.counters)
        self.period_ns = NS / self.params.rate_hz
        self.aa_hold = None if state.aa_hold is None else np.array(state.aa_hold, float)
        self.in_gap = bool(state.in_gap)

    def _snapshot(self) -> ResamplerState:
        return ResamplerState(_copy_pending(self.pending), self.next_k, self.cut_ns, self.distance, self.prev_speed,
                              self.seen_gps, self.fast_input, None if self.zi is None else self.zi.copy(),
                              dict(self.issues),
                              None if self.aa_hold is None else self.aa_hold.copy(), self.in_gap)

    def _accept(self, port: str, batch: Batch) -> None:
        if len(batch) == 0:
            return
        t = batch.t_ns
        cols = {c: np.asarray(batch[c], float) for c in batch.columns}
        old = self.pending.get(port)
        held = old is not None and old[0].size > 0
        # the live case: new samples after everything held, in order, no duplicates; nothing to sort or drop
        in_order = ((self.cut_ns is None or t[0] > self.cut_ns) and (not held or t[0] > old[0][-1])
                    and (t.size == 1 or bool(np.all(t[1:] > t[:-1]))))
        if not in_order:
            self.issues["out_of_order"] += int(np.sum(np.diff(t) < 0))
            order = np.argsort(t, kind="stable")
            t, cols = t[order], {c: a[order] for c, a in cols.items()}
            keep = np.ones(t.size, bool)
            keep[1:] = t[1:] != t[:-1]
            self.issues["duplicates"] += int(np.sum(~keep))
            if self.cut_ns is not None:
                # a sample at the last emitted grid time itself is not late: it is the next interpolation's
                # anchor (a GPS fix that arrives just after the suspension sample of its own time)
                late = t < self.cut_ns
                self.issues["late"] += int(np.sum(late & keep))
                keep &= ~late
            if held:
                dup = np.isin(t, old[0]) & keep
                keep &= ~dup
                self.issues["duplicates"] += int(np.sum(dup))
            t, cols = t[keep], {c: a[keep] for c, a in cols.items()}
        if port == "suspension":
            cols = self._antialias(t, cols)
        if port == "gps":
            self.seen_gps = True
        if held:
            t_all = np.concatenate([old[0], t])
            merged = {}
            for c in set(old[1]) | set(cols):
                a = old[1].get(c, np.full(old[0].size, np.nan))
                b = cols.get(c, np.full(t.size, np.nan))
                merged[c] = np.concatenate([a, b])
            if in_order:  # already in time order
                self.pending[port] = (t_all, merged)
            else:
                order = np.argsort(t_all, kind="stable")
                self.pending[port] = (t_all[order], {c: a[order] for c, a in merged.items()})
        else:
            self.pending[port] = (t, cols)

    def _antialias(self, t: np.ndarray, cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if self.fast_input is None and t.size >= 8:
            self.fast_input = bool(np.median(np.diff(t)) < self.period_ns / 1.5)
        if not self.fast_input or t.size == 0:
            return cols
        fs_in = NS / float(np.median(np.diff(t))) if t.size >= 2 else 2 * self.params.rate_hz
        sos = butter(4, min(self.params.antialias_hz, 0.45 * fs_in), fs=fs_in, output="sos")
        names = [c for c in ("acc_sprung", "acc_unsprung") if c in cols]
        # a NaN entering the IIR would poison its state for good: the filter sees the last finite value
        # held, and the output there stays NaN (filled on the grid like any null value)
        hold = self.aa_hold if self.aa_hold is not None and self.aa_hold.size == len(names) else np.full(
            len(names), np.nan)
        src = {}
        for i, c in enumerate(names):
            x = np.asarray(cols[c], float)
            ok = np.isfinite(x)
            idx = np.maximum.accumulate(np.where(ok, np.arange(x.size), -1))
            held = np.where(idx >= 0, x[np.maximum(idx, 0)], hold[i])
            if ok.any():
                hold[i] = x[np.flatnonzero(ok)[-1]]
            src[c] = (np.where(np.isfinite(held), held, 0.0), ok)
        self.aa_hold = hold
        if self.zi is None:
            self.zi = np.stack([sosfilt_zi(sos) * src[c][0][0] for c in names])
        out = dict(cols)
        zi = self.zi.copy()
        for i, c in enumerate(names):
            y, zi[i] = sosfilt(sos, src[c][0], zi=zi[i])
            out[c] = np.where(src[c][1], y, np.nan)
        self.zi = zi
        return out

    def _process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        for port in ("suspension", "speed", "gps"):
            if port in inputs:
                self._accept(port, inputs[port])
        return self._emit(final=False)

    def _flush(self) -> dict[str, Batch]:
        return self._emit(final=True)

    def _last(self, port: str) -> int | None:
        pend = self.pending.get(port)
        return int(pend[0][-1]) if pend is not None and pend[0].size else None

    def _emit(self, final: bool) -> dict[str, Batch]:
        susp = self.pending.get("suspension")
        if susp is None or susp[0].size == 0:
            return {}
        ts, raw = susp
        if self.next_k is None:
            self.next_k = int(np.ceil(ts[0] / self.period_ns))
        sc, fmask, limit = self._fill(ts, raw, final)
        k_end = self._k_end(ts, final, limit)
        if k_end is None:
            return {}
        # gaps beyond max_gap_s: the grid stops at the sample before one and restarts at the one after
        long_gaps = np.flatnonzero(np.diff(ts) > self.params.max_gap_s * NS)
        pieces: list[Batch] = []
        restart = False
        for j in long_gaps.tolist():
            a, b = int(ts[j]), int(ts[j + 1])
            k_resume = int(np.ceil(b / self.period_ns))
            if k_resume <= self.next_k:
                continue  # already past this gap
            if k_resume > k_end:  # nothing after the gap can be emitted yet: stop before it, restart later
                k_end = min(k_end, int(np.floor(a / self.period_ns)))
                break
            k_stop = min(k_end, int(np.floor(a / self.period_ns)))
            if k_stop >= self.next_k:
                pieces.append(self._emit_range(ts, sc, raw, fmask, k_stop, restart))
                restart = False
            if self.cut_ns is not None:  # the distance across the gap, from the speed samples in it
                self.distance += self._speed_integral(self.cut_ns, round(k_resume * self.period_ns))
                self.prev_speed = None
            self.next_k = k_resume
            restart = True
            self.issues["long_gaps"] = self.issues.get("long_gaps", 0) + 1
        if k_end >= self.next_k:
            pieces.append(self._emit_range(ts, sc, raw, fmask, k_end, restart))
        pieces = [p for p in pieces if len(p)]
        if not pieces:
            return {}
        return {"out": pieces[0] if len(pieces) == 1 else Batch.concat(pieces)}

    def _speed_integral(self, t0: int, t1: int) -> float:
        """The integral of the speed (linear between its samples, held outside, non-finite = 0), m, over [t0, t1]."""
        pend = self.pending.get("speed")
        if pend is None or pend[0].size == 0 or t1 <= t0:
            return 0.0
        t, v = pend[0], pend[1]["speed"]
        inner = t[(t > t0) & (t < t1)]
        tt = np.concatenate([[t0], inner, [t1]]).astype(np.float64)
        vv = np.interp(tt, t, v)
        vv = np.where(np.isfinite(vv), vv, 0.0)
        return float(np.sum(0.5 * (vv[1:] + vv[:-1]) * np.diff(tt)) / NS)

    def _fill(self, ts: np.ndarray, raw: Mapping[str, np.ndarray],
              final: bool) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], int | None]:
        """The suspension with its short NaN runs filled, which samples were, and the time (ns) before
        which the grid can be built now (a run whose right-hand samples have not all arrived; None: no
        such run)."""
        p = self.params
        if p.fill_samples <= 0:
            return dict(raw), {}, None
        vals, masks, limit = {}, {}, None
        for c, v in raw.items():
            if c not in SUSP:
                vals[c] = v
                continue
            vals[c], masks[c], first = fill_nan_runs(ts, v, p.fill_samples, p.fill_points, final)
            if first is not None:  # the interpolation's stencil reaches interp_points samples past a grid point
                t_lim = int(ts[max(0, first - max(1, p.interp_points))])
                limit = t_lim if limit is None else min(limit, t_lim)
        return vals, masks, limit

    def _k_end(self, ts: np.ndarray, final: bool, limit: int | None = None) -> int | None:
        """The last grid index that can be emitted now (every channel has data at or past it, the reorder
        window and the fill stencils are past it), or None."""
        horizon = int(ts[-1])
        if not final:
            p = self.params
            horizon -= int(round(p.reorder_s * NS))
            if p.fill_samples > 0:  # a time gap's stencil reaches fill_points samples past its interval
                horizon = min(horizon, int(ts[max(0, ts.size - p.fill_points)]))
            if p.interp_points > 1:  # the interpolation's stencil reaches interp_points samples past the point
                horizon = min(horizon, int(ts[max(0, ts.size - p.interp_points)]))
            if limit is not None:
                horizon = min(horizon, limit)
            for port, timeout in (("speed", self.params.speed_timeout_s), ("gps", self.params.gps_timeout_s)):
                last = self._last(port)
                if last is None:
                    if port == "speed" and ts[-1] - ts[0] <= timeout * NS:
                        return None  # wait for the first speed sample
                    continue
                if ts[-1] - last <= timeout * NS:
                    horizon = min(horizon, last)
        k_end = int(np.floor(horizon / self.period_ns))
        return None if k_end < self.next_k else k_end

    def _emit_range(self, ts: np.ndarray, sc: Mapping[str, np.ndarray], raw: Mapping[str, np.ndarray],
                    fmask: Mapping[str, np.ndarray], k_end: int, restart: bool) -> Batch:
        """Grid points next_k..k_end (``restart``: the first one follows a long gap: flagged, no distance step)."""
        grid = np.round(np.arange(self.next_k, k_end + 1) * self.period_ns).astype(np.int64)
        out = {c: _interp_stencil(ts, sc[c], grid, self.params.interp_points) if c in sc
               else np.full(grid.size, np.nan) for c in SUSP}
        # gaps: grid points between two suspension samples further apart than gap_s are not filled
        idx = np.clip(np.searchsorted(ts, grid, side="left"), 0, ts.size - 1)
        exact = ts[idx] == grid
        lo = ts[np.clip(idx - 1, 0, ts.size - 1)]
        inside = ~exact & ((ts[idx] - lo) > self.params.gap_s * NS)
        inside |= grid < ts[0]
        filled = self._filled_points(ts, sc, raw, fmask, grid, idx, exact, inside, out)
        gap = np.zeros(grid.size)
        if grid.size:
            starts = np.flatnonzero(~inside[1:] & inside[:-1]) + 1
            gap[starts] = 1.0
            self.issues["gaps"] += int(starts.size)
            if (restart or self.in_gap) and not inside[0]:  # a gap that ended with the previous range
                gap[0] = 1.0
                self.issues["gaps"] += 1
            self.in_gap = bool(inside[-1])
        spd = self._interp("speed", grid, "speed", self.params.speed_timeout_s)
        spd = np.where(np.isfinite(spd), spd, 0.0)
        lat = self._interp("gps", grid, "latitude", self.params.gps_timeout_s, from_first=False)
        lon = self._interp("gps", grid, "longitude", self.params.gps_timeout_s, from_first=False)
        step = np.empty(grid.size)
        step[0] = 0.0 if self.prev_speed is None else 0.5 * (self.prev_speed + spd[0]) / self.params.rate_hz
        step[1:] = 0.5 * (spd[1:] + spd[:-1]) / self.params.rate_hz
        dist = np.cumsum(np.concatenate([[self.distance], step]))[1:]  # sequential: chunked == one pass
        self.distance, self.prev_speed = float(dist[-1]), float(spd[-1])
        self.next_k, self.cut_ns = k_end + 1, int(grid[-1])
        for port in ("suspension", "speed", "gps"):
            self._consume(port, int(grid[-1]))
        keep = ~inside
        cols = {c: out[c][keep] for c in SUSP}
        cols.update(speed=spd[keep], distance=dist[keep], latitude=lat[keep], longitude=lon[keep],
                    gap=gap[keep], filled=filled[keep])
        self.issues["filled"] = self.issues.get("filled", 0) + int(np.count_nonzero(filled[keep]))
        return Batch(grid[keep], cols)

    def _filled_points(self, ts: np.ndarray, sc: Mapping[str, np.ndarray], raw: Mapping[str, np.ndarray],
                       fmask: Mapping[str, np.ndarray], grid: np.ndarray, idx: np.ndarray, exact: np.ndarray,
                       inside: np.ndarray,
                       out: dict[str, np.ndarray]) -> np.ndarray:
        """The ``filled`` bit mask of the grid points (the values in short time gaps re-interpolated in ``out``).

        A grid point is filled for a channel when one of its two neighbouring samples (the sample itself
        when it is on one) had a null value that was filled, or when it lies in a time gap (an interval
        of the suspension longer than 1.5 x the shorter of the intervals next to it: a missing row);
        in a gap of at most ``fill_samples`` missing samples its values come from the Lagrange stencil of the
        measured samples (``raw``: a null value next to the gap, filled or not yet, is not a node)."""
        p = self.params
        filled = np.zeros(grid.size)
        if p.fill_samples <= 0 or grid.size == 0:
            return filled
        left = np.clip(idx - 1, 0, ts.size - 1)
        for c, bit in FILL_BITS.items():
            m = fmask.get(c)
            if m is not None and m.any():
                filled += bit * np.where(exact, m[idx], m[left] | m[idx])
        d = np.diff(ts).astype(float)
        if d.size < 2:
            return np.minimum(filled, 3.0)
        ref = np.minimum(np.concatenate([[np.inf], d[:-1]]), np.concatenate([d[1:], [np.inf]]))
        gap_iv = d > 1.5 * ref  # interval j: a missing row between samples j and j + 1
        j = idx - 1
        hit = ~exact & ~inside & (j >= 0) & gap_iv[np.clip(j, 0, d.size - 1)]
        if hit.any():
            filled[hit] = 3.0
            for jj in np.unique(j[hit]).tolist():
                missing = int(round(d[jj] / ref[jj])) - 1
                if missing > p.fill_samples:
                    continue  # a longer gap (up to gap_s): linear, flagged
                sel = hit & (j == jj)
                for c in SUSP:
                    if c in raw and c in sc:
                        out[c][sel] = interp_across(ts, raw[c], jj, grid[sel], p.fill_points, sc[c])
        bits = np.minimum(filled, 3.0).astype(np.int64)
        for c, bit in FILL_BITS.items():  # a value not filled (NaN: not measured) is not flagged
            bits &= ~np.where(np.isnan(out[c]), int(bit), 0)
        return bits.astype(float)

    def _consume(self, port: str, cut: int) -> None:
        """Drop samples no longer needed: keep the newest one at or before ``cut`` to interpolate from (the
        suspension: the newest fill_samples + fill_points + 1, the stencil of a gap reaching past ``cut``)."""
        pend = self.pending.get(port)
        if pend is None or pend[0].size == 0:
            return
        t, cols = pend
        keep = self.params.fill_samples + self.params.fill_points + 1 if (
            port == "suspension" and self.params.fill_samples > 0) else 1
        if port == "suspension":
            keep = max(keep, self.params.interp_points + 1)
        j = max(0, int(np.searchsorted(t, cut, side="right")) - keep)
        self.pending[port] = (t[j:], {c: a[j:] for c, a in cols.items()})

    def _interp(self, port: str, grid: np.ndarray, col: str, timeout_s: float, from_first: bool = True) -> np.ndarray:
        """The channel at the grid points, the same whatever the batches (given input in time order):

        * linear between two samples at most ``timeout_s`` apart; across a longer gap the earlier sample is
          held up to and including the later one's time (what is emitted once the wait times out);
        * the last sample held after it;
        * before the first sample: that sample held back (``from_first``: speed, whose first sample is
          waited for), or NaN up to and including its time (GPS, which is not waited for: a grid point at
          the first fix's own time may be emitted before the fix arrives).
        """
        pend = self.pending.get(port)
        if pend is None or pend[0].size == 0 or col not in pend[1]:
            return np.full(grid.size, np.nan)
        t, v = pend[0], pend[1][col]
        res = np.interp(grid, t, v)  # holds the end values outside the known range
        if not from_first and (self.cut_ns is None or t[0] > self.cut_ns):  # t[0] is the first sample
            res[grid <= t[0]] = np.nan
        if t.size >= 2:
            i = np.searchsorted(t, grid, side="left")  # the first sample at or after each grid point
            ok = (i >= 1) & (i < t.size)
            ii = np.where(ok, i, 1)
            hold = ok & ((t[ii] - t[ii - 1]) > timeout_s * NS)
            res[hold] = v[ii[hold] - 1]
        return res


def _interp_stencil(ts: np.ndarray, v: np.ndarray, grid: np.ndarray, side: int) -> np.ndarray:
    """``v`` (at times ``ts``; null values already filled) at the grid points: the Lagrange polynomial through the
    ``side`` samples each side where they are finite and regularly spaced (no interval over 1.5 x the shortest),
    else linear (also on a sample itself, and where fewer than ``side`` samples lie on a side). A grid point 2 or
    3 samples from a filled value (not flagged: ``filled`` marks the two next to it) carries a small part of the
    fill's error (its outer stencil weights, about 0.1-0.15 at side 3)."""
    y = np.interp(grid, ts, v)
    if side < 2 or ts.size < 2 * side or grid.size == 0:
        return y
    i = np.searchsorted(ts, grid, side="right")  # the first sample after each grid point
    ok = (i - side >= 0) & (i + side <= ts.size)
    ok &= ts[np.clip(i - 1, 0, ts.size - 1)] != grid
    rows = np.flatnonzero(ok)
    if rows.size == 0:
        return y
    idx = i[rows, None] + np.arange(-side, side)
    tn = (ts[idx] - grid[rows, None]).astype(float) * 1e-9  # node times relative to the grid point (s)
    vn = v[idx]
    dt = np.diff(tn, axis=1)
    reg = (dt.max(axis=1) <= 1.5 * dt.min(axis=1)) & np.all(np.isfinite(vn), axis=1)
    tn, vn, rows = tn[reg], vn[reg], rows[reg]
    w = np.ones(tn.shape)
    for a in range(2 * side):
        for b in range(2 * side):
            if a != b:
                w[:, a] *= (0.0 - tn[:, b]) / (tn[:, a] - tn[:, b])
    y[rows] = np.sum(w * vn, axis=1)
    return y
