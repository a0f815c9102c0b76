"""Segment analysis kernel: IRI, ISO 8608 class and position of one road segment.

Pure function over the samples of one segment (plus a lead-in from the previous one):

* standard IRI (golden car, roadstream.analysis.iri) of the estimated profile, resampled in
  distance onto ``dx`` (0.05 m) and started ``lead_in`` metres before the segment so that
  the car's 11 m initialisation falls outside the segment;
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

from dataclasses import dataclass

import numpy as np

from ..analysis.iri import iri_continuous, iri_cumulative, iri_stroke
from ..analysis.iso8608 import classify, fit_gd_n0

__all__ = ["SegmentSpec", "analyse_segment", "FLAG_LOW_SPEED", "FLAG_GAP", "FLAG_SHORT", "SEGMENT_COLUMNS"]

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
    flags = 0
    sp = speed[seg]
    row["speed_mean"] = float(np.mean(sp)) if sp.size else 0.0
    if row["speed_mean"] < spec.min_speed:
        flags |= FLAG_LOW_SPEED
    if np.any(gap[seg] > 0):
        flags |= FLAG_GAP
    ok = np.isfinite(elevation) & np.isfinite(distance)
    d, z, s = distance[ok], elevation[ok], sigma[ok]
    if d.size < 2 or d[-1] - max(d[0], start - 1e9) < 0.9 * spec.length or (d[-1] - start) < 0.9 * (end - start):
        flags |= FLAG_SHORT
    valid = np.flatnonzero(np.isfinite(lat[seg]) & np.isfinite(lon[seg]))
    if valid.size:
        i0, i1 = seg.start + valid[0], seg.start + valid[-1]
        row.update(start_lat=lat[i0], start_lon=lon[i0], end_lat=lat[i1], end_lon=lon[i1])
    st = stroke[seg]
    if st.size and np.all(np.isfinite(st)) and end > start:
        row["iri_stroke"] = iri_stroke(st, dt, end - start)
    row["flags"] = float(flags)
    # distance must increase for the profile; drop standstill samples
    keep = np.concatenate([[True], np.diff(d) > 1e-6])
    d, z, s = d[keep], z[keep], s[keep]
    if d.size < 4 or d[-1] - d[0] < spec.event_window:
        return row
    x = np.arange(d[0], d[-1], spec.dx)
    y = np.interp(x, d, z)
    i_start = int(np.searchsorted(x, start))
    i_end = min(int(np.searchsorted(x, end)), x.size - 1)
    if i_end - i_start < 2:
        return row  # too little of the segment left to say anything (flagged short)
    iri = _iri_between(y, spec.dx, i_start, i_end)
    row["iri"] = iri
    sx = np.interp(x, d, np.where(np.isfinite(s), s, 0.0))
    if np.any(sx > 0) and spec.n_draws > 1:
        rng = np.random.default_rng([spec.seed, int(round(start * 100))])
        k = max(1, int(round(1.0 / spec.dx)))
        kern = np.ones(k) / np.sqrt(k)
        draws = []
        for _ in range(spec.n_draws):
            e = np.convolve(rng.standard_normal(x.size + k - 1), kern, mode="valid")[: x.size]
            draws.append(_iri_between(y + sx * e, spec.dx, i_start, i_end))
        row["iri_sigma"] = float(np.std(draws, ddof=1))
    segz = y[i_start:i_end]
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
    if i_end - i_start < 2:
        return row
    win = iri_continuous(y[i_start:i_end + 1], spec.dx, window=spec.event_window, step=1.0, start_m=float(x[i_start]))
    if win:
        worst = max(win, key=lambda w: w.iri_m_per_km)
        if worst.iri_m_per_km > max(spec.event_factor * iri, spec.event_min_iri):
            row["event_distance"] = 0.5 * (worst.start_m + worst.end_m)
            row["event_iri"] = worst.iri_m_per_km
    return row


def _iri_between(y: np.ndarray, dx: float, i0: int, i1: int) -> float:
    """IRI (m/km) over samples i0..i1 of a golden car started at sample 0."""
    c = iri_cumulative(y, dx)
    finite = np.flatnonzero(np.isfinite(c))
    i1 = min(i1, int(finite[-1]))
    if i1 <= i0:
        return float("nan")
    total1, total0 = c[i1] * i1, c[i0] * i0
    return float((total1 - total0) / (i1 - i0))
