"""Per-vehicle IRI calibration: one factor per vehicle puts every car on the reference's scale.

Why
---
A car's IRI estimate carries a multiplicative bias of its own: the estimator was trained
on a nominal car, the real one differs (mass, tyre, dampers), and the estimate's amplitude
is off by a few per cent on every road. Fusing passes by their uncertainty cannot remove
it (the segments' ``iri_sigma`` does not see a bias), and the fleet's mean bias stays in
the map. Measured in ``roadstream fleet-demo --vehicles 5``: the ratio of a car's segment
IRI to the true IRI is constant within about +-2 % over classes A-D, and differs between
cars (0.91-1.02). So one factor per vehicle, the practice of RoadLab Pro and Roadroid
(calibrate each vehicle on a surveyed stretch), removes most of the error.

Model and fit
-------------
For a pass of vehicle ``v`` over map segment ``c`` with raw IRI ``x_vc``::

    log x_vc = log I_c - b_v + e_vc         factor s_v = exp(b_v), calibrated IRI = s_v x_vc

:func:`fit_calibration` estimates ``b_v`` with medians (robust to a bad pass):

1. **reference**: every vehicle with ``min_passes`` or more passes over *reference*
   segments (known IRI ``I_c``, e.g. a profilometer survey, :meth:`MapStore.set_reference`)
   gets ``b_v = median(log I_c - log x_vc)``;
2. **transfer**: then, round by round, the calibrated vehicles' passes give each other
   segment its log IRI ``l_c`` = the median over vehicles of each one's ``mean(log x + b)``; every
   vehicle still without a factor and with ``min_passes`` or more passes on such segments gets
   ``b_v = median(l_c - log x_vc)``
   (a car that never drove the reference is calibrated through the cars that did);
3. **relative** (opt-in, ``relative=True``): the vehicles still without a factor, per
   group connected by shared segments, are put on one common scale by alternating medians
   with the geometric mean of their factors fixed at 1 (the fleet's consensus: it removes
   the spread between cars, not their common bias);
4. the rest keep factor 1 (method ``none``).

``sigma`` is the standard error of ``b_v`` (the relative standard error of the factor):
``1.2533 * 1.4826 * MAD / sqrt(n)`` (the median's efficiency times the robust spread),
plus, for a transfer, the mean sigma of the vehicles it came through, in quadrature.
``spread`` is the robust spread of the vehicle's per-pass log ratios (1.4826 * MAD): its
repeatability once calibrated.

Robustness: a segment's level in the transfer and relative steps is the median over *vehicles*
of each vehicle's mean (one vehicle's many passes weigh as one vehicle, one vehicle far off
does not move it), and a fitted factor
outside [1/``max_factor``, ``max_factor``] (default 5: no real car is that far off) is refused:
the vehicle keeps factor 1 (method ``none``). :func:`snap_reference` reports a feature whose
coordinates are not numbers in range as a problem, like any other bad feature.

>>> passes = [("car1", "k1", 2.0), ("car1", "k2", 4.0), ("car1", "k3", 8.0),
...           ("car2", "k2", 3.6), ("car2", "k4", 9.0), ("car2", "k5", 1.8), ("car2", "k3", 7.2)]
>>> cal = fit_calibration(passes, {"k1": 2.2, "k2": 4.4, "k3": 8.8}, min_passes=2)
>>> [(c.vehicle, round(c.factor, 3), c.method) for c in cal.values()]
[('car1', 1.1, 'reference'), ('car2', 1.222, 'reference')]
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from statistics import median
from typing import Any

from .geo import heading_deg

__all__ = ["METHODS", "VehicleCalibration", "fit_calibration", "snap_reference"]

METHODS = ("reference", "transfer", "relative", "manual", "none")
_MAD_TO_SIGMA = 1.4826
_MEDIAN_EFFICIENCY = 1.2533


@dataclass(frozen=True)
class VehicleCalibration:
    """One vehicle's IRI factor: ``calibrated IRI = factor * raw IRI``."""

    vehicle: str
    factor: float = 1.0
    sigma: float = math.nan  # standard error of log(factor)
    passes: int = 0  # passes the factor was fitted on
    method: str = "none"
    spread: float = math.nan  # robust spread of the per-pass log ratios

    def __post_init__(self) -> None:
        if not (isinstance(self.factor, (int, float)) and math.isfinite(self.factor) and self.factor > 0):
            raise ValueError(f"calibration of {self.vehicle!r}: factor must be a positive number, got {self.factor!r}")
        if self.method not in METHODS:
            raise ValueError(f"calibration of {self.vehicle!r}: method {self.method!r}: known: {', '.join(METHODS)}")

    def to_dict(self) -> dict[str, Any]:
        return {k: (v if not isinstance(v, float) or math.isfinite(v) else None) for k, v in asdict(self).items()}


def _robust(values: list[float]) -> tuple[float, float, float]:
    """(median, standard error of the median, robust spread) of log ratios."""
    m = median(values)
    mad = median(abs(v - m) for v in values)
    spread = _MAD_TO_SIGMA * mad
    return m, _MEDIAN_EFFICIENCY * spread / math.sqrt(len(values)), spread


def fit_calibration(passes: Iterable[tuple[str, str, float]], reference: Mapping[str, float] | None = None, *,
                    min_passes: int = 3, relative: bool = False, iterations: int = 50, max_factor: float = 5.0
                    ) -> dict[str, VehicleCalibration]:
    """Fit one IRI factor per vehicle from ``(vehicle, segment key, raw IRI)`` passes (see the module doc).

    ``reference`` maps segment keys to their known IRI (m/km). Passes with a non-positive or
    non-finite IRI are ignored. Returns every vehicle seen, sorted by id.
    """
    if min_passes < 1:
        raise ValueError(f"fit_calibration: min_passes must be >= 1, got {min_passes}")
    if not max_factor > 1:
        raise ValueError(f"fit_calibration: max_factor must be > 1, got {max_factor}")
    lim = math.log(max_factor)
    ref = {k: math.log(v) for k, v in (reference or {}).items()
           if isinstance(v, (int, float)) and math.isfinite(v) and v > 0}
    by_vehicle: dict[str, dict[str, list[float]]] = {}
    for vehicle, key, iri in passes:
        by_vehicle.setdefault(vehicle, {})
        if isinstance(iri, (int, float)) and not isinstance(iri, bool) and math.isfinite(iri) and iri > 0:
            by_vehicle[vehicle].setdefault(key, []).append(math.log(iri))
    out: dict[str, VehicleCalibration] = {}
    b: dict[str, float] = {}
    sig: dict[str, float] = {}

    def fit(vehicle: str, levels: Mapping[str, float], method: str, extra_sigma: float = 0.0) -> bool:
        ratios = [levels[k] - lx for k, lxs in by_vehicle[vehicle].items() if k in levels for lx in lxs]
        if len(ratios) < min_passes:
            return False
        m, se, spread = _robust(ratios)
        if abs(m) > lim:  # an absurd factor (a broken sensor, forged passes): refused
            return False
        se = math.hypot(se, extra_sigma)
        b[vehicle], sig[vehicle] = m, se
        out[vehicle] = VehicleCalibration(vehicle, math.exp(m), se, len(ratios), method, spread)
        return True

    # 1. reference
    for v in sorted(by_vehicle):
        fit(v, ref, "reference")
    # 2. transfer, round by round (all vehicles of a round see the same levels: order-independent)
    while ref and b:
        levels = _levels(by_vehicle, b, fixed=ref)
        mean_sigma = sum(sig.values()) / len(sig)
        added = [v for v in sorted(by_vehicle) if v not in b and fit(v, levels, "transfer", mean_sigma)]
        if not added:
            break
    # 3. relative, per connected group of the vehicles left
    if relative:
        for group in _groups({v: by_vehicle[v] for v in by_vehicle if v not in b}):
            _fit_relative(group, by_vehicle, min_passes, iterations, out, lim)
    # 4. the rest
    for v in by_vehicle:
        out.setdefault(v, VehicleCalibration(v))
    return {v: out[v] for v in sorted(out)}


def _levels(by_vehicle: Mapping[str, Mapping[str, list[float]]], b: Mapping[str, float],
            fixed: Mapping[str, float] | None = None, only: Iterable[str] | None = None) -> dict[str, float]:
    """Per segment, the median over the vehicles in ``b`` of each one's mean calibrated log IRI (one vehicle's
    many passes weigh as one vehicle, and one vehicle far off does not move it; ``fixed`` segments keep
    theirs)."""
    acc: dict[str, list[float]] = {}
    for v in (only if only is not None else b):
        for k, lxs in by_vehicle[v].items():
            acc.setdefault(k, []).append(sum(lxs) / len(lxs) + b[v])
    levels = {k: median(vals) for k, vals in acc.items()}
    levels.update(fixed or {})
    return levels


def _groups(by_vehicle: Mapping[str, Mapping[str, list[float]]]) -> list[list[str]]:
    """Vehicles connected by shared segments (union-find), each group sorted."""
    parent = {v: v for v in by_vehicle}

    def root(v: str) -> str:
        while parent[v] != v:
            parent[v] = parent[parent[v]]
            v = parent[v]
        return v

    owner: dict[str, str] = {}
    for v in sorted(by_vehicle):
        for k in by_vehicle[v]:
            if k in owner:
                parent[root(v)] = root(owner[k])
            else:
                owner[k] = v
    groups: dict[str, list[str]] = {}
    for v in sorted(by_vehicle):
        groups.setdefault(root(v), []).append(v)
    return [g for g in groups.values() if len(g) > 1]


def _fit_relative(group: list[str], by_vehicle: Mapping[str, Mapping[str, list[float]]], min_passes: int,
                  iterations: int, out: dict[str, VehicleCalibration], lim: float = math.inf) -> None:
    b = {v: 0.0 for v in group}
    for _ in range(iterations):
        levels = _levels(by_vehicle, b, only=group)
        new = {}
        for v in group:
            ratios = [levels[k] - lx for k, lxs in by_vehicle[v].items() for lx in lxs]
            new[v] = median(ratios) if ratios else 0.0
        mean = sum(new.values()) / len(new)
        new = {v: x - mean for v, x in new.items()}
        done = max(abs(new[v] - b[v]) for v in group) < 1e-12
        b = new
        if done:
            break
    levels = _levels(by_vehicle, b, only=group)
    for v in group:
        # shared segments only: a segment this vehicle alone drove says nothing about its scale
        shared = {k for k in by_vehicle[v] if any(k in by_vehicle[u] for u in group if u != v)}
        ratios = [levels[k] - lx for k, lxs in by_vehicle[v].items() if k in shared for lx in lxs]
        if len(ratios) < min_passes:
            continue
        _, se, spread = _robust(ratios)
        if abs(b[v]) > lim:
            continue
        out[v] = VehicleCalibration(v, math.exp(b[v]), se, len(ratios), "relative", spread)


def snap_reference(aggregator: Any, features: Iterable[Mapping[str, Any]], source: str = "reference"
                   ) -> tuple[list[tuple[str, float, str]], list[str]]:
    """Match reference segments (GeoJSON LineString features with an ``iri`` property, m/km) to map segments.

    A feature matches the map segment its midpoint and heading would join as a pass
    (:meth:`Aggregator.match`). Returns ``(key, iri, source)`` for the matched ones and a
    one-line reason for each feature that did not match.
    """
    matched: list[tuple[str, float, str]] = []
    problems: list[str] = []
    for i, f in enumerate(features):
        name = f"reference feature {i}"
        if not isinstance(f, Mapping) or not isinstance(f.get("geometry") or {}, Mapping) or not isinstance(
                f.get("properties") or {}, Mapping):
            problems.append(f"{name}: not a GeoJSON Feature object")
            continue
        geom = f.get("geometry") or {}
        coords = geom.get("coordinates") or []
        iri = (f.get("properties") or {}).get("iri")
        if geom.get("type") != "LineString" or not isinstance(coords, list) or len(coords) < 2:
            problems.append(f"{name}: geometry must be a LineString of 2 or more points, got {geom.get('type')!r}")
            continue
        if not (isinstance(iri, (int, float)) and not isinstance(iri, bool) and math.isfinite(iri) and 0 < iri <= 50):
            problems.append(f"{name}: property iri must be a positive number up to 50 (m/km), got {str(iri)[:40]}")
            continue
        ends = (coords[0], coords[-1])
        if not all(isinstance(c, (list, tuple)) and len(c) >= 2 and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in c[:2])
                and abs(c[0]) <= 180 and abs(c[1]) <= 90 for c in ends):
            problems.append(f"{name}: coordinates must be [longitude, latitude] numbers in range, got "
                            f"{str(ends[0])[:40]} ... {str(ends[1])[:40]}")
            continue
        (lon0, lat0), (lon1, lat1) = ends[0][:2], ends[1][:2]
        cell = aggregator.match(0.5 * (lat0 + lat1), 0.5 * (lon0 + lon1), heading_deg(lat0, lon0, lat1, lon1))
        if cell is None:
            problems.append(f"{name}: no map segment within {aggregator.params.match_radius_m:g} m and "
                            f"{aggregator.params.max_heading_deg:g} deg of its midpoint")
            continue
        matched.append((cell.key, float(iri), str((f.get("properties") or {}).get("source") or source)))
    return matched, problems
