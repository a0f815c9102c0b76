"""Segment analysis kernel: IRI, ISO 8608 class and position of one road segment.

Pure function over the samples of one segment (plus a lead-in from the previous one):

* standard IRI (golden car, roadstream.analysis.iri) of the estimated profile, resampled in
  distance onto ``dx`` (0.05 m) and started ``lead_in`` metres before the segment so that
  the car's 11 m initialisation falls outside the segment. The resampling is a cubic spline through
  the samples (:func:`profile_on_grid`), not linear: the samples lie V / 100 Hz apart (0.22 m at
  80 km/h), and linear interpolation between them is a low-pass in distance that took 3.1 % of the
  IRI at 65-90 km/h and 1.1 % at 40-65 km/h (the spline: 0.2 % and 0.0 %; tools/iri_study.py);
* its uncertainty: the IRI of ``n_draws`` profiles perturbed by the estimator's sigma
  (smoothed over 1 m, i.e. correlated like the estimation error), 1-sigma spread;
* Eq. 2 IRI from the vehicle's own estimated stroke rate (roadstream.analysis.iri.iri_stroke);
* the ISO 8608 class from the unbiased Gd(n0) fit (roadstream.analysis.iso8608) with its
  confidence, the confidence reduced by the probability mass the IRI uncertainty moves;
* localised roughness: the worst ``event_window`` (10 m) sliding IRI, flagged as an event
  when above ``event_factor`` x the segment IRI and ``event_min_iri``;
* flags (bits): 1 low speed (mean below ``min_speed``), 2 a gap inside, 4 short (< 90 %).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ..analysis.iri import iri_continuous, iri_cumulative, iri_stroke
from ..analysis.iso8608 import classify, fit_gd_n0

__all__ = ["SegmentSpec", "analyse_segment", "profile_on_grid", "NETWORK_COLUMNS", "NetworkCutSpec", "NetState",
           "net_append", "net_cut", "net_state", "FLAG_LOW_SPEED", "FLAG_GAP", "FLAG_SHORT", "SEGMENT_COLUMNS"]

FLAG_LOW_SPEED, FLAG_GAP, FLAG_SHORT = 1, 2, 4
CLASS_LETTERS = "ABCDEFGH"
SEGMENT_COLUMNS = ("start_distance", "end_distance", "iri", "iri_sigma", "iri_stroke", "class_index", "gq_n0",
                   "speed_mean", "start_lat", "start_lon", "end_lat", "end_lon", "samples", "confidence", "flags",
                   "event_distance", "event_iri")


@dataclass(frozen=True)
class SegmentSpec:
    length: float = 100.0  # m
    dx: float = 0.05  # m, resampling step of the profile
    min_speed: float = 15.0 / 3.6  # m/s
    event_window: float = 10.0  # m
    event_factor: float = 2.0
    event_min_iri: float = 4.0  # m/km
    n_draws: int = 8
    seed: int = 0


def analyse_segment(spec: SegmentSpec, start: float, end: float, distance: np.ndarray, elevation: np.ndarray,
                    sigma: np.ndarray, speed: np.ndarray, lat: np.ndarray, lon: np.ndarray, stroke: np.ndarray,
                    gap: np.ndarray, n_in_segment: int, dt: float) -> dict[str, float]:
    """One segment's row (SEGMENT_COLUMNS). Arrays hold the lead-in then the segment's samples."""
    row = dict.fromkeys(SEGMENT_COLUMNS, np.nan)
    row.update(start_distance=start, end_distance=end, samples=float(n_in_segment), flags=0.0)
    seg = slice(distance.size - n_in_segment, distance.size)
    sp = speed[seg]
    row["speed_mean"] = float(np.mean(sp)) if sp.size else 0.0
    ok = np.isfinite(elevation) & np.isfinite(distance)
    d, z, s = distance[ok], elevation[ok], sigma[ok]
    row["flags"] = float(_flags(spec, row["speed_mean"], gap[seg], d, start, end))
    _add_position(row, seg, lat, lon)
    st = stroke[seg]
    if st.size and np.all(np.isfinite(st)) and end > start:
        row["iri_stroke"] = iri_stroke(st, dt, end - start)
    # distance must increase for the profile; drop standstill samples
    keep = np.concatenate([[True], np.diff(d) > 1e-6])
    d, z, s = d[keep], z[keep], s[keep]
    if d.size < 4 or d[-1] - d[0] < spec.event_window:
        return row
    x = np.arange(d[0], d[-1], spec.dx)
    y = profile_on_grid(d, z, x)
    i_start = int(np.searchsorted(x, start))
    i_end = min(int(np.searchsorted(x, end)), x.size - 1)
    if i_end - i_start < 2:
        return row  # too little of the segment left to say anything (flagged short)
    iri = _iri_between(y, spec.dx, i_start, i_end)
    row["iri"] = iri
    sx = np.interp(x, d, np.where(np.isfinite(s), s, 0.0))
    if np.any(sx > 0) and spec.n_draws > 1:
        row["iri_sigma"] = _iri_sigma(spec, start, y, sx, i_start, i_end)
    _add_class(spec, row, y[i_start:i_end], iri)
    _add_event(spec, row, x, y, i_start, i_end, iri)
    return row


def profile_on_grid(d: np.ndarray, z: np.ndarray, x: np.ndarray, min_step: float = 0.1) -> np.ndarray:
    """The profile sampled at distances ``d`` (strictly increasing) on the grid ``x``: a not-a-knot cubic spline
    through each run of regularly spaced samples (every interval within a factor 2 of its neighbours and at
    least min_step / 2, the run's median at least ``min_step`` m, at least 4 samples), linear elsewhere: where
    the samples are dense (slow driving, where linear loses nothing) and where the spacing jumps (the car
    stopping, a gap: a spline through near-duplicate noisy samples would ring into its neighbours).

    Why: linear interpolation between samples h apart keeps (2 + cos(2 pi n h)) / 3 of a component's power
    on average over the grid points, 0.73 at a 1 m wavelength with h = 0.22 m (80 km/h at 100 Hz), which
    the IRI and the class fit read as a smoother road.

    >>> d = np.arange(0.0, 20.0, 0.2); x = np.arange(0.5, 19.0, 0.05)
    >>> bool(np.max(np.abs(profile_on_grid(d, np.sin(2 * np.pi * d), x) - np.sin(2 * np.pi * x))) < 0.01)
    True
    """
    out = np.interp(x, d, z)
    if d.size < 4:
        return out
    from scipy.interpolate import CubicSpline

    h = np.diff(d)
    ratio = h[1:] / h[:-1]
    # runs of intervals: cut where the spacing jumps (a factor 2) and at dense intervals (under half of
    # min_step: the car all but stopped); a run is splined when its median spacing is at least min_step.
    # Deciding per run, not per interval, keeps a drive near min_step / 10 ms (36 km/h) in one run: one
    # spline per run, not one per stretch between intervals that happen to fall under the threshold
    cut = np.zeros(h.size + 1, bool)
    cut[np.flatnonzero((ratio > 2.0) | (ratio < 0.5)) + 1] = True
    dense = h < 0.5 * min_step
    cut[:-1] |= dense
    cut[1:] |= dense
    cut[0] = cut[-1] = True
    bounds = np.flatnonzero(cut)
    for i0, i1 in zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True):  # intervals [i0, i1): nodes i0..i1
        if i1 - i0 < 3 or dense[i0] or float(np.median(h[i0:i1])) < min_step:
            continue
        sel = (x >= d[i0]) & (x <= d[i1])
        if sel.any():
            out[sel] = CubicSpline(d[i0:i1 + 1], z[i0:i1 + 1])(x[sel])
    return out


def _flags(spec: SegmentSpec, speed_mean: float, gap: np.ndarray, d: np.ndarray, start: float, end: float) -> int:
    """FLAG_LOW_SPEED (mean speed below ``min_speed``), FLAG_GAP (a gap inside), FLAG_SHORT (the finite
    profile ``d`` covers under 90 % of the segment)."""
    flags = 0
    if speed_mean < spec.min_speed:
        flags |= FLAG_LOW_SPEED
    if np.any(gap > 0):
        flags |= FLAG_GAP
    if d.size < 2 or d[-1] - max(d[0], start - 1e9) < 0.9 * spec.length or (d[-1] - start) < 0.9 * (end - start):
        flags |= FLAG_SHORT
    return flags


def _add_position(row: dict[str, float], seg: slice, lat: np.ndarray, lon: np.ndarray) -> None:
    """The segment's first and last finite GPS position (left NaN without one)."""
    valid = np.flatnonzero(np.isfinite(lat[seg]) & np.isfinite(lon[seg]))
    if valid.size:
        i0, i1 = seg.start + valid[0], seg.start + valid[-1]
        row.update(start_lat=lat[i0], start_lon=lon[i0], end_lat=lat[i1], end_lon=lon[i1])


def _iri_sigma(spec: SegmentSpec, start: float, y: np.ndarray, sx: np.ndarray, i_start: int, i_end: int) -> float:
    """1-sigma spread of the IRI of ``n_draws`` profiles perturbed by ``sx`` x noise smoothed over 1 m (seeded
    by the spec's seed and the segment's start, so a segment's draws do not depend on the batch cut)."""
    rng = np.random.default_rng([spec.seed, int(round(start * 100))])
    k = max(1, int(round(1.0 / spec.dx)))
    kern = np.ones(k) / np.sqrt(k)
    draws = []
    for _ in range(spec.n_draws):
        e = np.convolve(rng.standard_normal(y.size + k - 1), kern, mode="valid")[: y.size]
        draws.append(_iri_between(y + sx * e, spec.dx, i_start, i_end))
    return float(np.std(draws, ddof=1))


def _add_class(spec: SegmentSpec, row: dict[str, float], segz: np.ndarray, iri: float) -> None:
    """ISO 8608 class, Gd(n0) and confidence of the segment's profile ``segz`` (at least half a segment); the
    confidence is reduced when the IRI uncertainty could move the class."""
    if segz.size >= 2 and segz.size * spec.dx >= 0.5 * spec.length:
        fit = fit_gd_n0(segz - np.mean(segz), spec.dx)
        row["gq_n0"] = fit.gd_n0
        row["class_index"] = float(CLASS_LETTERS.index(fit.road_class))
        row["confidence"] = float(fit.confidence)
    if np.isfinite(row["class_index"]) and np.isfinite(row["iri_sigma"]) and iri > 0:
        # the class's PSD level scales with IRI^2: widen by the relative IRI spread
        rel = 2.0 * row["iri_sigma"] / iri
        lo, hi = classify(row["gq_n0"] * np.exp(-rel)), classify(row["gq_n0"] * np.exp(rel))
        if lo != hi:
            row["confidence"] *= 1.0 / (1.0 + rel)


def _add_event(spec: SegmentSpec, row: dict[str, float], x: np.ndarray, y: np.ndarray, i_start: int, i_end: int,
               iri: float) -> None:
    """The worst ``event_window`` sliding IRI, as an event when above ``event_factor`` x the segment's IRI and
    ``event_min_iri``."""
    win = iri_continuous(y[i_start:i_end + 1], spec.dx, window=spec.event_window, step=1.0, start_m=float(x[i_start]))
    if win:
        worst = max(win, key=lambda w: w.iri_m_per_km)
        if worst.iri_m_per_km > max(spec.event_factor * iri, spec.event_min_iri):
            row["event_distance"] = 0.5 * (worst.start_m + worst.end_m)
            row["event_iri"] = worst.iri_m_per_km


def _iri_between(y: np.ndarray, dx: float, i0: int, i1: int) -> float:
    """IRI (m/km) over samples i0..i1 of a golden car started at sample 0."""
    c = iri_cumulative(y, dx)
    finite = np.flatnonzero(np.isfinite(c))
    i1 = min(i1, int(finite[-1]))
    if i1 <= i0:
        return float("nan")
    total1, total0 = c[i1] * i1, c[i0] * i0
    return float((total1 - total0) / (i1 - i0))


# ---- segments fixed to a road network (docs/network.md) ------------------------------------
# Rows are map-matched (position + heading over the last ``heading_base`` metres) to (way, direction),
# the raw labels are smoothed by a majority over +-``mode_window`` metres of distance, and each run of
# one label is a *visit* of a lane. When a visit ends (the car turned, left the network, or the stream
# ended) its chainage is fused with the odometer: chainage = a + direction * distance, with ``a`` the
# median over the visit's matched rows (a 1.5 m GPS error shrinks to ~0.2 m), so every pass cuts the
# way at the same chainage. The visit's ends snap to a junction of the way within ``snap`` metres; every
# fixed bin [k L, (k+1) L] of the way (a tail under L/2 joins the last bin) that the visit covers is one
# segment, analysed by analyse_segment with a lead-in from the same lane only (none on the first bin).

NETWORK_COLUMNS = ("way_index", "direction", "chainage_start", "chainage_end")
_NET_BUF = ("t_ns", "distance", "elevation", "sigma", "speed", "latitude", "longitude", "stroke_rate", "gap",
            "m_label", "m_chain", "label")


@dataclass(frozen=True)
class NetworkCutSpec:
    length: float = 100.0  # m, bin length along the way
    lead_in: float = 20.0  # m, golden-car run-in from the same lane
    tolerance: float = 15.0  # m, map-matching distance
    max_heading: float = 60.0  # deg, map-matching heading tolerance
    heading_base: float = 15.0  # m of distance over which the heading is taken
    mode_window: float = 5.0  # m, +- window of the label majority
    snap: float = 25.0  # m, a visit's end snaps to a junction this close
    min_visit: float = 20.0  # m, shorter visits are ignored
    max_visit: float = 5000.0  # m, a longer visit is closed there (bounds the buffer)
    edge_tol: float = 1.0  # m, a bin is complete when covered to within this of its edges


@dataclass(frozen=True)
class NetState:
    """The network cutter's whole state (chunked == one pass: every decision waits for its data)."""

    buf: dict[str, np.ndarray]
    n_labelled: int = 0  # rows [0, n_labelled) carry their smoothed label
    done: int = 0  # rows [0, done) belong to visits already cut
    d0: float = float("nan")  # distance of the stream's first row
    d_last: float = -np.inf  # the running maximum of the distance (the buffer's distance is made monotone)
    ways: tuple[str, ...] = ()  # way ids in the order first reported (way_index indexes this)


def net_state() -> NetState:
    return NetState({c: np.zeros(0, np.int64 if c == "t_ns" else float) for c in _NET_BUF})


def net_append(spec: NetworkCutSpec, net: Any, state: NetState, cols: dict[str, np.ndarray]) -> NetState:
    """Append rows (columns of _NET_BUF[:9]) and match them to the network (raw label, chainage)."""
    d = np.asarray(cols["distance"], float)
    d = np.maximum.accumulate(np.concatenate([[state.d_last], np.where(np.isfinite(d), d, -np.inf)]))[1:]
    n = d.size
    if n == 0:
        return state
    d0 = state.d0 if np.isfinite(state.d0) or not np.isfinite(d[0]) else float(d[0])
    if not np.isfinite(d0) and np.isfinite(d).any():
        d0 = float(d[np.isfinite(d)][0])
    new = {c: np.asarray(cols[c]) for c in _NET_BUF[:9]}
    new["distance"] = d
    new["m_label"] = np.full(n, -1.0)
    new["m_chain"] = np.full(n, np.nan)
    new["label"] = np.full(n, -2.0)
    buf = {c: np.concatenate([state.buf[c], new[c]]) for c in _NET_BUF}
    st = replace(state, buf=buf, d0=d0, d_last=float(d[-1]))
    return _match_rows(st, net, n, spec.heading_base, spec.tolerance, spec.max_heading)


def _match_rows(st: NetState, net: Any, n_new: int, base: float, tol: float, max_head: float) -> NetState:
    b = st.buf
    n = b["distance"].size
    d = b["distance"]
    x, y = net.to_xy(b["latitude"], b["longitude"])
    valid = np.flatnonzero(np.isfinite(x) & np.isfinite(y) & np.isfinite(d))
    rows = np.arange(n - n_new, n)
    ref = d[rows] - base
    heading = np.full(rows.size, np.nan)
    if valid.size:
        k = np.searchsorted(d[valid], ref, side="right") - 1
        okk = (k >= 0) & np.isfinite(ref) & (ref >= st.d0)
        j = valid[np.clip(k, 0, valid.size - 1)]
        okk &= d[j] >= ref - 5.0
        hx, hy = x[rows] - x[j], y[rows] - y[j]
        okk &= np.hypot(hx, hy) > 0.2 * base
        heading = np.where(okk, np.degrees(np.arctan2(hx, hy)) % 360.0, np.nan)
    way, chain, direc, _ = net.match_xy(x[rows], y[rows], heading, tol, max_head)
    lab = np.where(way >= 0, 2 * way + (direc > 0), -1).astype(float)
    m_label, m_chain = b["m_label"].copy(), b["m_chain"].copy()
    m_label[rows], m_chain[rows] = lab, chain
    return replace(st, buf={**b, "m_label": m_label, "m_chain": m_chain})


def _smooth_labels(st: NetState, spec: NetworkCutSpec, final: bool) -> NetState:
    """Majority label over +-mode_window of distance (unmatched rows count half), once the window is in."""
    b = st.buf
    d, raw = b["distance"], b["m_label"]
    n = d.size
    i0 = st.n_labelled
    H = spec.mode_window
    i1 = n if final else int(np.searchsorted(d, st.d_last - H, side="left"))  # rows with d + H < d_last
    if i1 <= i0:
        return st
    rows = np.arange(i0, i1)
    lo = np.searchsorted(d, d[rows] - H, side="left")
    hi = np.searchsorted(d, d[rows] + H, side="right")
    a, z = int(lo.min()), int(hi.max())
    seg = raw[a:z]
    cands = np.unique(seg)
    best = np.full(rows.size, -np.inf)
    out = np.full(rows.size, -1.0)
    for u in cands:  # ascending, -1 first: ties go to the lower label
        cs = np.concatenate([[0.0], np.cumsum(seg == u)])
        cnt = (cs[hi - a] - cs[lo - a]) * (0.5 if u < 0 else 1.0)
        win = cnt > best
        best = np.where(win, cnt, best)
        out = np.where(win, u, out)
    label = b["label"].copy()
    label[rows] = out
    return replace(st, buf={**b, "label": label}, n_labelled=i1)


def net_cut(spec: NetworkCutSpec, seg: SegmentSpec, net: Any, state: NetState, final: bool
            ) -> tuple[NetState, list[dict[str, float]], list[int]]:
    """Smooth the new labels, cut every visit that has ended into its fixed bins; (state, rows, times)."""
    st = _smooth_labels(state, spec, final)
    rows: list[dict[str, float]] = []
    times: list[int] = []
    while True:
        visit = _next_visit(st, spec, final)
        if visit is None:
            break
        i0, i1 = visit
        lab = int(st.buf["label"][i0])
        if lab >= 0:
            st = _cut_visit(spec, seg, net, st, i0, i1, lab, rows, times)
        st = replace(st, done=i1 + 1)
    return _trim(st, spec), rows, times


def _next_visit(st: NetState, spec: NetworkCutSpec, final: bool) -> tuple[int, int] | None:
    """(first, last row) of the next visit that has ended and whose exit snap is in the buffer, else None."""
    b = st.buf
    i0, n_lab = st.done, st.n_labelled
    if i0 >= n_lab:
        return None
    lab, d = b["label"], b["distance"]
    change = np.flatnonzero(lab[i0 + 1:n_lab] != lab[i0])
    i1 = i0 + int(change[0]) if change.size else n_lab - 1
    closed = change.size > 0 or (final and n_lab == d.size)
    long_end = int(np.searchsorted(d, d[i0] + spec.max_visit, side="right"))
    if long_end <= i1:  # a visit longer than max_visit closes there (the buffer stays bounded)
        i1, closed = max(i0, long_end - 1), True
    if not closed:
        return None
    if not final and not st.d_last > d[i1] + spec.snap + 1.0:
        return None
    return i0, i1


def _way_bins(length: float, L: float) -> np.ndarray:
    k = int(np.floor(length / L + 1e-9))
    edges = [i * L for i in range(k + 1)]
    if length - edges[-1] > 1e-6:
        if length - edges[-1] < 0.5 * L and len(edges) > 1:
            edges[-1] = length
        else:
            edges.append(length)
    return np.array(edges)


def _cut_visit(spec: NetworkCutSpec, seg: SegmentSpec, net: Any, st: NetState, i0: int, i1: int, lab: int,
               rows: list[dict[str, float]], times: list[int]) -> NetState:
    b = st.buf
    d = b["distance"]
    if d[i1] - d[i0] < spec.min_visit:
        return st
    way_id = net.way_ids[lab // 2]
    direc = 1 if lab % 2 else -1
    w = net.ways[way_id]
    mine = np.flatnonzero(b["m_label"][i0:i1 + 1] == lab) + i0
    mine = mine[np.isfinite(b["m_chain"][mine]) & np.isfinite(d[mine])]
    if mine.size < 10:
        return st
    a = float(np.median(b["m_chain"][mine] - direc * d[mine]))
    c_first, c_last = a + direc * float(d[i0]), a + direc * float(d[i1])
    j = np.array(w.junctions)
    # a visit's labels start late and end late at a turn (the heading lags): each end snaps to the nearest
    # junction within snap, on either side
    c_in, c_out = _snap(j, c_first, spec.snap), _snap(j, c_last, spec.snap)
    # never claim road the data does not cover (the stream's first row, the buffer's last)
    d_lo, d_hi = max(float(d[0]), st.d0), float(d[-1])
    c_in = a + direc * max(direc * (c_in - a), d_lo)
    c_out = a + direc * min(direc * (c_out - a), d_hi)
    lo, hi = sorted((c_in, c_out))
    edges = _way_bins(w.length, spec.length)
    ways = st.ways
    for e0, e1 in zip(edges[:-1], edges[1:], strict=True):
        ov_lo, ov_hi = max(e0, lo), min(e1, hi)
        if ov_hi - ov_lo <= spec.edge_tol:
            continue
        complete = e0 >= lo - spec.edge_tol and e1 <= hi + spec.edge_tol
        ce, cx = (ov_lo, ov_hi) if direc > 0 else (ov_hi, ov_lo)
        # the lead-in never crosses a junction: every route into the bin runs the golden car in alike
        if direc > 0:
            cl = max(ce - spec.lead_in, lo, float(j[j <= ce + spec.edge_tol].max(initial=-np.inf)))
        else:
            cl = min(ce + spec.lead_in, hi, float(j[j >= ce - spec.edge_tol].min(initial=np.inf)))
        d_start, d_end, d_lead = direc * (ce - a), direc * (cx - a), direc * (cl - a)
        i_end = int(np.searchsorted(d, d_end, side="left"))
        i_end = min(i_end, d.size - 1)
        i_start = int(np.searchsorted(d, d_start, side="left"))
        i_lead = int(np.searchsorted(d, d_lead, side="left"))
        if i_end - i_start < 2:
            continue
        sl = slice(i_lead, i_end + 1)
        ts = b["t_ns"][i_start:i_end + 1]
        dt = float(np.median(np.diff(ts))) / 1e9 if ts.size >= 2 else 0.01
        seg_end = d_end if d[i_end] >= d_end else float(d[i_end])
        row = analyse_segment(seg, d_start, seg_end, d[sl], b["elevation"][sl], b["sigma"][sl],
                              b["speed"][sl], b["latitude"][sl], b["longitude"][sl], b["stroke_rate"][sl],
                              b["gap"][sl], i_end + 1 - i_start, dt)
        row["samples"] = float(i_end - i_start)
        flags = int(row["flags"]) & ~FLAG_SHORT
        if not complete or (ov_hi - ov_lo) < 0.5 * spec.length:
            flags |= FLAG_SHORT
        row["flags"] = float(flags)
        (la0, lo0), (la1, lo1) = net.point(way_id, ce), net.point(way_id, cx)
        row.update(start_lat=la0, start_lon=lo0, end_lat=la1, end_lon=lo1)
        if way_id not in ways:
            ways = (*ways, way_id)
        row.update(way_index=float(ways.index(way_id)), direction=float(direc), chainage_start=float(ov_lo),
                   chainage_end=float(ov_hi))
        rows.append(row)
        times.append(int(b["t_ns"][i_end]))
    return replace(st, ways=ways)


def _snap(junctions: np.ndarray, c: float, snap: float) -> float:
    k = int(np.argmin(np.abs(junctions - c)))
    return float(junctions[k]) if abs(junctions[k] - c) <= snap else c


def _trim(st: NetState, spec: NetworkCutSpec) -> NetState:
    """Drop rows no later decision looks at (the look-backs are bounded: snap, heading base, majority)."""
    b = st.buf
    d = b["distance"]
    n = d.size
    if n == 0:
        return st
    first = min(st.done, st.n_labelled, n - 1)
    keep_d = d[first] - (spec.snap + spec.heading_base + spec.mode_window + 10.0)
    k = int(np.searchsorted(d, keep_d, side="left"))
    k = min(k, st.done, st.n_labelled)
    if k <= 0:
        return st
    return replace(st, buf={c: a[k:] for c, a in b.items()}, n_labelled=st.n_labelled - k, done=st.done - k)
