"""Random road profiles after ISO 8608, generated in distance.

Symbols:

    n        spatial frequency, cycles/m;  n0 = 0.1 cycles/m (reference)
    Gd(n)    one-sided displacement PSD, m^3;  Gd(n) = Gd(n0) (n / n0)^-w, waviness w = 2
    nc       cut-off spatial frequency of Eq. 1, 0.01 cycles/m
    dx       distance step of the generated profile, m

Two methods:

* ``"ou"`` — Eq. 1 of Qian et al. (2024) in distance, dz/dx = -2 pi nc z + 2 pi n0 sqrt(Gd(n0)/2) w(x),
  discretised exactly as an Ornstein-Uhlenbeck process (never Euler). Its one-sided PSD is
  Gd(n0) n0^2 / (n^2 + nc^2), which is the ISO line above nc. Eq. 1 taken literally, with
  sqrt(Gd(n0)) instead of sqrt(Gd(n0)/2), doubles the PSD (half a class too rough).
* ``"harmonic"`` — ISO 8608 harmonic superposition: z(x) = sum_i sqrt(2 Gd(n_i) dn) cos(2 pi n_i x + phi_i)
  over a uniform frequency grid, with uniform random phases.

A route is a list of segments (class or Gd(n0), length). Class changes are continuous: the
OU state carries over the boundary while its noise level changes; the harmonic profile is one
set of phases scaled by sqrt(Gd(n0)(x)), with that scale ramped smoothly (raised cosine in
log Gd over ``transition_m``). Generation depends only on distance, so the same route and seed
give the same road at any speed.

>>> r = generate_route([("A", 50.0), ("C", 50.0)], seed=1)
>>> r.distance[-1] >= 100.0, r.road_class[0], r.road_class[-1]
(True, 'A', 'C')
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import numpy as np

from roadstream.analysis.iso8608 import CLASS_LETTERS, GD_A

__all__ = [
    "N0", "NC", "ISO_CLASSES", "RoadError", "Segment", "RoadProfile", "class_gd_n0", "classify_gd_n0",
    "generate_route", "parse_route",
]

N0 = 0.1  # reference spatial frequency, cycles/m
NC = 0.01  # Eq. 1 cut-off spatial frequency, cycles/m
WAVINESS = 2.0

#: Geometric-mean Gd(n0) per ISO 8608 class, m^3 (Table 1 of the paper for A-E).
ISO_CLASSES: dict[str, float] = {c: GD_A * 4.0**i for i, c in enumerate(CLASS_LETTERS)}


class RoadError(ValueError):
    """A road specification is invalid (unknown class, negative length, ...)."""


def class_gd_n0(road_class: str | float) -> float:
    """Gd(n0) in m^3 for a class letter, or a positive number passed through."""
    if isinstance(road_class, str):
        key = road_class.strip().upper()
        if key not in ISO_CLASSES:
            raise RoadError(f"road class {road_class!r}: unknown; known: {', '.join(ISO_CLASSES)} or a Gd(n0) in m^3")
        return ISO_CLASSES[key]
    value = float(road_class)
    if not np.isfinite(value) or value <= 0:
        raise RoadError(f"road Gd(n0) {road_class!r}: must be a positive number of m^3")
    return value


def classify_gd_n0(gd_n0: float) -> str:
    """ISO 8608 class letter of a Gd(n0) (roadstream.analysis.iso8608.classify: geometric bounds)."""
    from ..analysis.iso8608 import classify

    return classify(gd_n0)


@dataclass(frozen=True)
class Segment:
    road_class: str | float
    length_m: float

    def __post_init__(self) -> None:
        class_gd_n0(self.road_class)
        if not np.isfinite(self.length_m) or self.length_m <= 0:
            raise RoadError(f"road segment length {self.length_m!r}: must be a positive number of metres")

    @property
    def gd_n0(self) -> float:
        return class_gd_n0(self.road_class)

    @property
    def label(self) -> str:
        return self.road_class.upper() if isinstance(self.road_class, str) else classify_gd_n0(self.gd_n0)


@dataclass(frozen=True)
class RoadProfile:
    """A road on a uniform distance grid. ``road_class``/``gq_n0`` are per sample."""

    distance: np.ndarray  # m, uniform, from 0
    elevation: np.ndarray  # m
    gq_n0: np.ndarray  # m^3, the class level in force at each sample
    road_class: np.ndarray  # str letters
    dx: float

    def at(self, x: np.ndarray) -> np.ndarray:
        """Elevation linearly interpolated at distances x."""
        return np.interp(x, self.distance, self.elevation)

    def class_at(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        i = np.clip(np.searchsorted(self.distance, x, side="right") - 1, 0, len(self.distance) - 1)
        return self.road_class[i], self.gq_n0[i]


def parse_route(spec: str | Sequence) -> list[Segment]:
    """``"A:100,B:100"`` or ``[("A", 100), ...]`` or ``[{"road_class": "A", "length_m": 100}]``."""
    items: list[Segment] = []
    if isinstance(spec, str):
        for part in filter(None, (p.strip() for p in spec.split(","))):
            cls, _, length = part.partition(":")
            try:
                items.append(Segment(cls, float(length)))
            except ValueError as exc:
                if isinstance(exc, RoadError):
                    raise
                raise RoadError(f"route segment {part!r}: expected CLASS:LENGTH_M, e.g. 'C:100'") from None
        return items
    for seg in spec:
        if isinstance(seg, Segment):
            items.append(seg)
        elif isinstance(seg, dict):
            items.append(Segment(seg["road_class"], float(seg["length_m"])))
        else:
            pair: Any = seg  # a (class, length) pair
            cls, length = pair
            items.append(Segment(cls, float(length)))
    if not items:
        raise RoadError("route: no segments")
    return items


def _per_sample_levels(segments: Sequence[Segment], x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ends = np.cumsum([s.length_m for s in segments])
    idx = np.minimum(np.searchsorted(ends, x, side="right"), len(segments) - 1)
    gd = np.array([s.gd_n0 for s in segments])[idx]
    labels = np.array([s.label for s in segments])[idx]
    return gd, labels, ends


def _ou(gd: np.ndarray, dx: float, rng: np.random.Generator) -> np.ndarray:
    a = 2 * np.pi * NC
    phi = np.exp(-a * dx)
    b2 = (2 * np.pi * N0) ** 2 * gd / 2.0  # one-sided PSD = Gd(n0) (n0^2/(n^2+nc^2))
    step_sd = np.sqrt(b2 * (1 - phi**2) / (2 * a))
    stat_sd = np.sqrt(b2[0] / (2 * a))
    from scipy.signal import lfilter

    eps = rng.standard_normal(gd.shape[0]) * step_sd
    eps[0] = rng.standard_normal() * stat_sd  # start in the stationary distribution
    return lfilter([1.0], [1.0, -phi], eps)


def _harmonic(gd: np.ndarray, dx: float, rng: np.random.Generator, ends: np.ndarray,
              transition_m: float, n_band: tuple[float, float], n_harmonics: int) -> np.ndarray:
    x = np.arange(gd.shape[0]) * dx
    n = np.linspace(n_band[0], n_band[1], n_harmonics)
    dn = n[1] - n[0]
    amp = np.sqrt(2 * (n / N0) ** (-WAVINESS) * dn)  # for Gd(n0) = 1
    phase = rng.uniform(0, 2 * np.pi, n_harmonics)
    base = np.zeros_like(x)
    chunk = max(1, int(4e6 // n_harmonics))
    for i in range(0, x.size, chunk):
        xs = x[i:i + chunk]
        base[i:i + chunk] = np.cos(2 * np.pi * np.outer(xs, n) + phase) @ amp
    log_gd = np.log(gd)
    if transition_m > 0 and len(ends) > 1:
        # raised-cosine ramp of log Gd across each boundary, so the scale (and z) is continuous
        log_gd_s = log_gd.copy()
        for e in ends[:-1]:
            lo, hi = np.log(gd[x < e][-1]), np.log(gd[x >= e][0])
            m = np.abs(x - e) < transition_m / 2
            w = 0.5 - 0.5 * np.cos(np.pi * (x[m] - (e - transition_m / 2)) / transition_m)
            log_gd_s[m] = lo + (hi - lo) * w
        log_gd = log_gd_s
    return np.sqrt(np.exp(log_gd)) * base


def generate_route(
    route: str | Sequence,
    *,
    seed: int = 0,
    dx: float = 0.05,
    method: str = "ou",
    transition_m: float = 2.0,
    n_band: tuple[float, float] = (0.011, 10.0),
    n_harmonics: int = 2000,
    lead_in_m: float = 0.0,
) -> RoadProfile:
    """Generate a route's road profile on a uniform distance grid of step ``dx``.

    ``lead_in_m`` adds that much road of the first segment's class before distance 0 is
    reached (it is included at the start; distance still starts at 0).
    """
    segments = parse_route(route)
    if lead_in_m > 0:
        segments = [Segment(segments[0].road_class, lead_in_m)] + segments
    if not (np.isfinite(dx) and dx > 0):
        raise RoadError(f"road dx {dx!r}: must be a positive number of metres")
    total = float(sum(s.length_m for s in segments))
    x = np.arange(int(np.ceil(total / dx)) + 1) * dx
    gd, labels, ends = _per_sample_levels(segments, x)
    rng = np.random.default_rng(seed)
    if method == "ou":
        z = _ou(gd, dx, rng)
    elif method == "harmonic":
        z = _harmonic(gd, dx, rng, ends, transition_m, n_band, n_harmonics)
    else:
        raise RoadError(f"road method {method!r}: unknown; known: 'ou', 'harmonic'")
    return RoadProfile(x, z, gd, labels, dx)


def profile_from_samples(distance: np.ndarray, elevation: np.ndarray, dx: float = 0.05,
                         road_class: str = "?") -> RoadProfile:
    """A measured profile resampled onto a uniform grid starting at distance 0."""
    d = np.asarray(distance, float) - float(distance[0])
    x = np.arange(int(np.floor(d[-1] / dx)) + 1) * dx
    z = np.interp(x, d, np.asarray(elevation, float))
    z = z - z.mean()
    return RoadProfile(x, z, np.full(x.shape, np.nan), np.full(x.shape, road_class), dx)


def segments_total_length(segments: Iterable[Segment]) -> float:
    return float(sum(s.length_m for s in segments))
