"""International Roughness Index: the standard golden car and the paper's Eq. 2.

Standard IRI (ASTM E1926, World Bank Technical Paper 46, Sayers 1995)
--------------------------------------------------------------------

The golden car is a quarter car normalised by its sprung mass, driven at V = 80 km/h
over the profile. Symbols:

    zs, zs'   sprung-mass displacement and velocity           (m, m/s)
    zu, zu'   unsprung-mass displacement and velocity         (m, m/s)
    y         profile elevation under the tyre                (m)
    k1 = kt/ms = 653 s^-2,  k2 = ks/ms = 63.3 s^-2,  c = cs/ms = 6.0 s^-1,  mu = mu/ms = 0.15

    zs'' = -c (zs' - zu') - k2 (zs - zu)
    zu'' = [c (zs' - zu') + k2 (zs - zu) - k1 (zu - y)] / mu

In state form x' = A x + B y with x = [zs, zs', zu, zu']. Because the model is linear,
it is run in slope form (every state differentiated with respect to distance), driven by
the profile slope s = dy/dx; then z1 - z3 = d(zs - zu)/dx = (zs' - zu')/V and

    IRI = (1/L) integral_0^L |zs' - zu'| / V dx = mean_k |z1_k - z3_k|      (m/m; x 1000 -> m/km)

Exact discretisation (Sayers' algorithm): over one sample interval dt = dx / V the slope is
held constant (the profile is linear between samples), so

    ST = expm(A dt),   PR = A^-1 (ST - I) B,   z_{k+1} = ST z_k + PR s_k

The 250 mm moving average is applied through the slope of the averaged profile,
s_k = (y[k + b] - y[k]) / (b dx) with b = round(0.25 / dx); for dx >= 0.25 m, b = 1 and the
average is skipped (the slope between neighbouring samples), as in TP-46 and in the
reference data for the real profile (0.25 m spacing). The car starts in steady state on the
average slope of the first 11 m: z = [s0, 0, s0, 0], s0 = (y[i11] - y[0]) / (i11 dx),
i11 = round(11 / dx).

Paper's Eq. 2 IRI
-----------------

Qian et al. (2024) Eq. 2 defines a vehicle-specific IRI from the vehicle's own suspension
stroke rate: IRI_2 = (1/L) sum_k |zs'_k - zu'_k| dt, reported here in m/km like the standard
IRI. It is not the standard IRI (a different car, a different speed).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import numba
import numpy as np
from scipy.linalg import expm

from .psd import check_profile

__all__ = [
    "GOLDEN_CAR",
    "GoldenCar",
    "IriSegment",
    "golden_car_matrices",
    "iri_continuous",
    "iri_cumulative",
    "iri_segments",
    "iri_stroke",
]

_BOX_LENGTH_M = 0.25
_INIT_LENGTH_M = 11.0


@dataclass(frozen=True)
class GoldenCar:
    """Golden-car parameters (per unit sprung mass) and the reference speed.

    >>> GOLDEN_CAR.k1, GOLDEN_CAR.speed_m_s
    (653.0, 22.22222222222222)
    """

    k1: float = 653.0
    k2: float = 63.3
    c: float = 6.0
    mu: float = 0.15
    speed_m_s: float = 80.0 / 3.6

    def state_space(self) -> tuple[np.ndarray, np.ndarray]:
        """Return (A, B) of x' = A x + B y, x = [zs, zs', zu, zu']."""
        k1, k2, c, mu = self.k1, self.k2, self.c, self.mu
        a = np.array(
            [
                [0.0, 1.0, 0.0, 0.0],
                [-k2, -c, k2, c],
                [0.0, 0.0, 0.0, 1.0],
                [k2 / mu, c / mu, -(k1 + k2) / mu, -c / mu],
            ]
        )
        b = np.array([0.0, 0.0, 0.0, k1 / mu])
        return a, b


GOLDEN_CAR = GoldenCar()


class IriSegment(NamedTuple):
    """IRI over one stretch of road: a (start_m, end_m, iri_m_per_km) tuple."""

    start_m: float
    end_m: float
    iri_m_per_km: float


def golden_car_matrices(dx: float, car: GoldenCar = GOLDEN_CAR) -> tuple[np.ndarray, np.ndarray]:
    """Exact one-step transition (ST, PR) of the golden car for a sample interval dx (m).

    >>> st, pr = golden_car_matrices(0.25)
    >>> st.shape, pr.shape
    ((4, 4), (4,))
    """
    _check_dx(dx)
    st, pr = _matrices(float(dx), car)
    return st.copy(), pr.copy()


@lru_cache(maxsize=32)
def _matrices(dx: float, car: GoldenCar) -> tuple[np.ndarray, np.ndarray]:
    a, b = car.state_space()
    st = expm(a * (dx / car.speed_m_s))
    pr = np.linalg.solve(a, (st - np.eye(4)) @ b)
    return st, pr


@numba.njit(cache=True)
def _golden_car_loop(st: np.ndarray, pr: np.ndarray, z: np.ndarray, slope: np.ndarray) -> np.ndarray:
    # the 4-state recursion of Sayers' algorithm, term by term in the same order as his Fortran
    z0, z1, z2, z3 = z[0], z[1], z[2], z[3]
    out = np.empty(slope.size)
    for k in range(slope.size):
        s = slope[k]
        n0 = st[0, 0] * z0 + st[0, 1] * z1 + st[0, 2] * z2 + st[0, 3] * z3 + pr[0] * s
        n1 = st[1, 0] * z0 + st[1, 1] * z1 + st[1, 2] * z2 + st[1, 3] * z3 + pr[1] * s
        n2 = st[2, 0] * z0 + st[2, 1] * z1 + st[2, 2] * z2 + st[2, 3] * z3 + pr[2] * s
        n3 = st[3, 0] * z0 + st[3, 1] * z1 + st[3, 2] * z2 + st[3, 3] * z3 + pr[3] * s
        z0, z1, z2, z3 = n0, n1, n2, n3
        out[k] = abs(z0 - z2)
    return out


def _check_dx(dx: float) -> None:
    if not (np.isfinite(dx) and dx > 0):
        raise ValueError(f"sample interval dx must be a positive finite number of metres, got {dx!r}")


def _as_profile(elevation: np.ndarray, dx: float, name: str = "elevation") -> np.ndarray:
    return check_profile(elevation, dx, 2, name)


def _box_samples(dx: float) -> int:
    return max(round(_BOX_LENGTH_M / dx), 1)


def _rectified_slope(y: np.ndarray, dx: float, car: GoldenCar) -> np.ndarray:
    """|z1 - z3| (m/m) after each of the len(y) - b steps of the golden car."""
    base = _box_samples(dx)
    slope = (y[base:] - y[:-base]) / (base * dx)
    i11 = min(round(_INIT_LENGTH_M / dx), y.size - 1)
    s0 = (y[i11] - y[0]) / (i11 * dx)
    st, pr = _matrices(float(dx), car)
    z = np.array([s0, 0.0, s0, 0.0])
    # compiled (the segment stage runs it ~10 times per 100 m segment, in the live loop)
    return _golden_car_loop(st, pr, z, np.ascontiguousarray(slope, dtype=np.float64))


def iri_cumulative(elevation: np.ndarray, dx: float, car: GoldenCar = GOLDEN_CAR) -> np.ndarray:
    """Cumulative standard IRI (m/km) from the first sample to each sample.

    Entry i is the IRI over the first i sample intervals (entry 0 is 0). With a 250 mm
    moving average of b > 1 samples (dx < 0.25 m) the averaged profile is b - 1 samples
    shorter, so the last b - 1 entries are NaN.

    >>> x = np.arange(0, 30.01, 0.25)
    >>> y = np.interp(x, [0, 1, 3, 5, 30], [0, 0, 0.02, 0, 0])
    >>> round(float(iri_cumulative(y, 0.25)[20]), 3)  # after 5 m of the TP-46 bump
    7.829
    """
    y = _as_profile(elevation, dx)
    rs = _rectified_slope(y, dx, car)
    out = np.full(y.size, np.nan)
    out[0] = 0.0
    out[1 : rs.size + 1] = 1000.0 * np.cumsum(rs) / np.arange(1, rs.size + 1)
    return out


def iri_segments(
    distance: np.ndarray,
    elevation: np.ndarray,
    segment_length: float = 100.0,
    start_m: float | None = None,
    car: GoldenCar = GOLDEN_CAR,
) -> list[IriSegment]:
    """Standard IRI over consecutive fixed segments of a uniformly sampled profile.

    The golden car starts at start_m (default: the first sample), initialised on the
    average slope of the 11 m that follow, and runs continuously across the segment
    boundaries: a segment's IRI is the mean rectified slope over its length. This is what
    the reference tool for tests/data/real_profile_1_iri_reference.csv does (re-initialising
    per segment is 1.5-19 % off it; running from the first sample instead of start_m, up
    to 1.2 %). An incomplete last segment is dropped; with dx < 0.25 m a segment needs
    the 0.25 m of profile past its end that its last moving-average window reaches.

    >>> x = np.arange(0, 200.01, 0.25)
    >>> [s.iri_m_per_km for s in iri_segments(x, 0 * x, 100.0)]
    [0.0, 0.0]
    """
    x, y, dx = _uniform(distance, elevation)
    _check_length(segment_length, "segment_length")
    first = 0 if start_m is None else round((start_m - x[0]) / dx)
    if start_m is not None and not (0 <= first < x.size - 1):
        raise ValueError(f"start_m {start_m!r} is outside the profile [{x[0]}, {x[-1]}] m")
    return _windows(y[first:], dx, float(x[first]), segment_length, segment_length, car)


def iri_continuous(
    elevation: np.ndarray,
    dx: float,
    window: float = 100.0,
    step: float | None = None,
    start_m: float = 0.0,
    car: GoldenCar = GOLDEN_CAR,
) -> list[IriSegment]:
    """Sliding-window standard IRI: the golden car runs once over the whole profile.

    Each report is the mean rectified slope over `window` metres, the windows advancing
    by `step` metres (default dx: one report per sample). start_m is the distance of the
    first sample. With step == window this equals iri_segments.

    >>> y = np.zeros(801)
    >>> len(iri_continuous(y, 0.25, window=100.0, step=50.0))
    3
    """
    y = _as_profile(elevation, dx)
    _check_length(window, "window")
    return _windows(y, dx, float(start_m), window, dx if step is None else step, car)


def _check_length(value: float, name: str) -> None:
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a positive number of metres, got {value!r}")


def _windows(
    y: np.ndarray, dx: float, x0: float, window: float, step: float, car: GoldenCar
) -> list[IriSegment]:
    n_win = round(window / dx)
    n_step = round(step / dx)
    if n_win < 1:
        raise ValueError(f"window {window!r} m is shorter than the sample interval {dx} m")
    if n_step < 1:
        raise ValueError(f"step {step!r} m is shorter than the sample interval {dx} m")
    if y.size < 2:
        return []
    rs = _rectified_slope(y, dx, car)
    csum = np.concatenate([[0.0], np.cumsum(rs)])
    starts = np.arange(0, rs.size - n_win + 1, n_step)
    vals = 1000.0 * (csum[starts + n_win] - csum[starts]) / n_win
    return [
        IriSegment(x0 + i * dx, x0 + (i + n_win) * dx, v)
        for i, v in zip(starts.tolist(), vals.tolist(), strict=True)
    ]


def _uniform(distance: np.ndarray, elevation: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    x = np.asarray(distance, dtype=float)
    y = np.asarray(elevation, dtype=float)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"distance and elevation must be 1-D of equal length, got {x.shape} and {y.shape}")
    if x.size < 2:
        raise ValueError(f"profile needs at least 2 samples, got {x.size}")
    steps = np.diff(x)
    dx = float(np.mean(steps))
    if not np.all(steps > 0) or np.max(np.abs(steps - dx)) > 1e-6 * max(dx, 1e-12) + 1e-9:
        raise ValueError(
            f"distance must be uniformly increasing; steps range {steps.min()!r}..{steps.max()!r} m"
            " (resample with roadstream.analysis.psd.resample_to_distance)"
        )
    _as_profile(y, dx)
    return x, y, dx


def iri_stroke(rel_velocity: np.ndarray, dt: float, distance_travelled: float) -> float:
    """Paper's Eq. 2 IRI (m/km): sum |zs' - zu'| dt / L for the vehicle's own suspension.

    >>> round(iri_stroke(np.full(100, 0.01), 0.01, 10.0), 9)  # 1 cm/s for 1 s over 10 m: 1 mm/m
    1.0
    """
    v = np.asarray(rel_velocity, dtype=float)
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be positive, got {dt!r}")
    if not (np.isfinite(distance_travelled) and distance_travelled > 0):
        raise ValueError(f"distance_travelled must be positive, got {distance_travelled!r}")
    bad = np.flatnonzero(~np.isfinite(v))
    if bad.size:
        raise ValueError(f"rel_velocity has a non-finite value {v[bad[0]]!r} at index {bad[0]}")
    return float(1000.0 * np.sum(np.abs(v)) * dt / distance_travelled)
