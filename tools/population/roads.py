"""Roads in distance: ISO 8608 harmonic superposition, routes with continuous class changes, a measured profile.

Symbols:

    x            distance along the road (m)
    n            spatial frequency (cycles/m), n0 = 0.1 cycles/m
    Gd(n)        one-sided displacement PSD (m^3): Gd(n) = Gd(n0) (n / n0)^-w, waviness w = 2 (ISO 8608)
    A_i, n_i, p_i  amplitude, frequency and phase of harmonic i

A class road is a sum of H cosines (harmonic superposition; roadstream's generator is an
exactly discretised Ornstein-Uhlenbeck filter instead, which this module does not use):

    z(x) = sum_i A_i cos(2 pi n_i x + p_i),   A_i = sqrt(2 Gd(n_i) dn_i),   p_i ~ U(0, 2 pi)

with the band [0.011, 10] cycles/m cut into H bins of equal width in log n, n_i drawn uniformly
inside bin i (so the road never repeats), dn_i the bin's width: each bin carries the variance
Gd(n_i) dn_i of the one-sided PSD. Class geometric means Gd(n0) (ISO 8608, Table 1 of the
paper): A 16, B 64, C 256, D 1024, E 4096 x 1e-6 m^3.

A route is a list of parts (a class letter, or "M" for the measured profile, and a length). Each
part has its own independent profile; at a boundary the two profiles are cross-faded with a
raised-cosine weight over ``crossfade_m`` (the weights sum to one), so the elevation and its
slope are continuous. The route is sampled on a uniform grid (default 0.025 m) and interpolated
by a cubic spline (the truth integrator's road).

The measured profile is shared/data/real_profile_1.txt (0.25 m spacing, 544 m; MIT licence,
roadstream/data/LICENSE-real_profile_1.txt), less its long-wave trend (>~200 m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline, LSQUnivariateSpline

__all__ = [
    "BAND",
    "CLASS_GD",
    "N0",
    "HarmonicRoad",
    "Part",
    "Road",
    "build_road",
    "harmonic_road",
    "iso_psd",
    "measured_profile",
]

N0 = 0.1
BAND: tuple[float, float] = (0.011, 10.0)
CLASS_GD: dict[str, float] = {"A": 16e-6, "B": 64e-6, "C": 256e-6, "D": 1024e-6, "E": 4096e-6}
TREND_KNOTS_M = 100.0
PROFILE_FILE = Path(__file__).resolve().parents[2] / "roadstream" / "data" / "real_profile_1.txt"  # data, not code


def iso_psd(n: np.ndarray | float, gd_n0: float, waviness: float = 2.0) -> np.ndarray:
    """ISO 8608 one-sided displacement PSD Gd(n) = Gd(n0) (n/n0)^-w (m^3)."""
    return gd_n0 * (np.asarray(n, dtype=float) / N0) ** (-waviness)


@dataclass(frozen=True)
class HarmonicRoad:
    """A sum of cosines in distance; call it on an array of distances (m) to get elevations (m).

    >>> r = harmonic_road(256e-6, np.random.default_rng(0))
    >>> round(float(np.std(r.on_grid(0.0, 0.05, 40000))), 3)   # a C road: ~15 mm rms over 0.011-10 /m
    0.015
    """

    n: np.ndarray
    amplitude: np.ndarray
    phase: np.ndarray

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        out = np.empty(x.size)
        w = 2 * np.pi * self.n
        for i in range(0, x.size, 1024):
            xs = x.ravel()[i:i + 1024]
            out[i:i + xs.size] = np.cos(np.outer(xs, w) + self.phase) @ self.amplitude
        return out.reshape(x.shape)

    def on_grid(self, x0: float, dx: float, count: int, block: int = 2048) -> np.ndarray:
        """Elevation at x0 + k dx, k = 0..count-1 (the same sum, by blocks: cos(a + b) split, ~20x faster)."""
        w = 2 * np.pi * self.n
        j = np.arange(block) * dx
        c, s = np.cos(np.outer(j, w)), np.sin(np.outer(j, w))
        out = np.empty(count)
        for k0 in range(0, count, block):
            m = min(block, count - k0)
            theta = w * (x0 + k0 * dx) + self.phase
            ac, as_ = self.amplitude * np.cos(theta), self.amplitude * np.sin(theta)
            out[k0:k0 + m] = c[:m] @ ac - s[:m] @ as_
        return out


def harmonic_road(gd_n0: float, rng: np.random.Generator, n_harmonics: int = 1500,
                  band: tuple[float, float] = BAND, waviness: float = 2.0) -> HarmonicRoad:
    """A random road of level ``gd_n0`` (m^3): ``n_harmonics`` cosines over ``band`` (cycles/m)."""
    if not (0 < band[0] < band[1]):
        raise ValueError(f"band must be 0 < low < high cycles/m, got {band!r}")
    edges = np.geomspace(band[0], band[1], n_harmonics + 1)
    dn = np.diff(edges)
    n = edges[:-1] + dn * rng.uniform(0.0, 1.0, n_harmonics)
    amp = np.sqrt(2.0 * iso_psd(n, gd_n0, waviness) * dn)
    return HarmonicRoad(n=n, amplitude=amp, phase=rng.uniform(0.0, 2 * np.pi, n_harmonics))


def measured_profile() -> tuple[np.ndarray, np.ndarray]:
    """The measured profile: distance from 0 (m, 0.25 m steps) and elevation less its long-wave trend (m).

    The trend is a least-squares cubic spline with knots every ``TREND_KNOTS_M`` (wavelengths of
    roughly 200 m and more: the hill the road lies on, 0.3 m rms); without it the cross-fade into the
    profile would be a ramp of decimetres. It changes the profile's 100 m IRI by < 0.5 %.
    """
    data = np.loadtxt(PROFILE_FILE)
    d, z = data[:, 0] - data[0, 0], data[:, 1] - data[0, 1]
    knots = np.arange(TREND_KNOTS_M, d[-1] - TREND_KNOTS_M / 2, TREND_KNOTS_M)
    return d, z - LSQUnivariateSpline(d, z, knots, k=3)(d)


@dataclass(frozen=True)
class Part:
    """One part of a route: ``kind`` a class letter A-E or "M" (the measured profile), ``length_m``."""

    kind: str
    length_m: float

    def __post_init__(self) -> None:
        if self.kind not in CLASS_GD and self.kind != "M":
            raise ValueError(f"part kind must be one of {sorted(CLASS_GD)} or 'M', got {self.kind!r}")
        if not self.length_m > 0:
            raise ValueError(f"part length must be > 0 m, got {self.length_m!r}")


@dataclass(frozen=True)
class Road:
    """A route sampled on x = x0 + k dx, its parts' spans, and a cubic spline through it."""

    x0: float
    dx: float
    z: np.ndarray
    parts: tuple[Part, ...]
    bounds: tuple[float, ...]  # part i spans [bounds[i], bounds[i + 1])
    crossfade_m: float
    spline: CubicSpline = field(repr=False, compare=False)

    @property
    def x(self) -> np.ndarray:
        return self.x0 + self.dx * np.arange(self.z.size)

    @property
    def x_end(self) -> float:
        return self.x0 + self.dx * (self.z.size - 1)

    def elevation(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(self.spline(x))

    def part_index(self, x: np.ndarray) -> np.ndarray:
        """Index of the part each distance lies in (-1 before the first, len(parts) after the last)."""
        return np.searchsorted(np.asarray(self.bounds), np.asarray(x, dtype=float), side="right") - 1

    def kind_at(self, x: np.ndarray) -> np.ndarray:
        i = np.clip(self.part_index(x), 0, len(self.parts) - 1)
        return np.array([p.kind for p in self.parts])[i]

    def clear_of_boundaries(self, x: np.ndarray, margin_m: float) -> np.ndarray:
        """True where x is more than crossfade_m/2 + margin_m from every inner part boundary."""
        inner = np.asarray(self.bounds[1:-1])
        if inner.size == 0:
            return np.ones(np.shape(x), dtype=bool)
        dist = np.min(np.abs(np.asarray(x, dtype=float)[..., None] - inner), axis=-1)
        return dist > self.crossfade_m / 2 + margin_m


def _raised_cosine(s: np.ndarray) -> np.ndarray:
    s = np.clip(s, 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * s)


def build_road(parts: list[Part] | tuple[Part, ...], rng: np.random.Generator, x0: float = 0.0, dx: float = 0.025,
               crossfade_m: float = 10.0, n_harmonics: int = 1500) -> Road:
    """The route ``parts`` laid end to end from ``x0`` (m), cross-faded at each boundary.

    >>> road = build_road([Part("A", 200.0), Part("E", 200.0)], np.random.default_rng(1))
    >>> bool(np.max(np.abs(np.diff(road.z))) < 0.01)   # no step at the class change
    True
    """
    parts = tuple(parts)
    if not parts:
        raise ValueError("a route needs at least one part")
    bounds = [float(x0)]
    for p in parts:
        bounds.append(bounds[-1] + float(p.length_m))
    count = math.floor((bounds[-1] - x0) / dx) + 1
    x = x0 + dx * np.arange(count)
    z = np.zeros(count)
    half = crossfade_m / 2
    prof_d = prof_z = prof_spline = None
    for i, p in enumerate(parts):
        lo, hi = bounds[i] - (half if i > 0 else 0.0), bounds[i + 1] + (half if i < len(parts) - 1 else 0.0)
        k0, k1 = max(0, math.floor((lo - x0) / dx)), min(count, math.ceil((hi - x0) / dx) + 1)
        xs = x[k0:k1]
        w = np.ones(xs.size)
        if i > 0:
            w *= _raised_cosine((xs - (bounds[i] - half)) / crossfade_m)
        if i < len(parts) - 1:
            w *= 1.0 - _raised_cosine((xs - (bounds[i + 1] - half)) / crossfade_m)
        if p.kind == "M":
            if prof_spline is None:
                prof_d, prof_z = measured_profile()
                prof_spline = CubicSpline(prof_d, prof_z)
            assert prof_d is not None
            span = hi - lo
            if span > prof_d[-1]:
                raise ValueError(f"measured part of {p.length_m} m (+ cross-fades) is longer than the "
                                 f"profile ({prof_d[-1]:.1f} m)")
            seg = prof_spline(xs - lo)
        else:
            seg = harmonic_road(CLASS_GD[p.kind], rng, n_harmonics).on_grid(float(xs[0]), dx, xs.size)
        z[k0:k1] += w * seg
    return Road(x0=float(x0), dx=float(dx), z=z, parts=parts, bounds=tuple(bounds), crossfade_m=float(crossfade_m),
                spline=CubicSpline(x, z))
