"""Sensor models: suspension accelerometers, wheel speed, GPS.

Accelerometers (vertical, up positive, gravity removed): the true acceleration at the
integrator rate passes a 4th-order Butterworth anti-alias low-pass (40 Hz by default),
is sampled at 100 Hz, scaled by (1 + scale_error), offset by a bias and gets white noise
(paper: sigma 0.001 m/s^2; realistic: 0.03 m/s^2). Wheel speed at 50 Hz, GPS at 10 Hz as
foxglove.LocationFix, positions along a route from a start coordinate and heading.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import butter, sosfilt, sosfilt_zi

__all__ = ["AccelSpec", "PAPER_NOISE", "REALISTIC_NOISE", "sample_accelerometer", "GpsSpec", "gps_track"]

PAPER_NOISE = 0.001  # m/s^2
REALISTIC_NOISE = 0.03  # m/s^2
EARTH_RADIUS_M = 6_371_008.8


@dataclass(frozen=True)
class AccelSpec:
    """One accelerometer channel. ``antialias_hz=None`` samples the true signal directly."""

    noise_sigma: float = PAPER_NOISE  # m/s^2
    bias: float = 0.0  # m/s^2
    scale_error: float = 0.0  # relative, e.g. 0.01 = +1 %
    antialias_hz: float | None = 40.0
    antialias_order: int = 4


def sample_accelerometer(a_true: np.ndarray, fs_in: float, decimation: int, spec: AccelSpec,
                         rng: np.random.Generator) -> np.ndarray:
    """Filter (causal), decimate by an integer factor, then apply scale, bias and noise."""
    a = np.asarray(a_true, float)
    if spec.antialias_hz is not None:
        sos = butter(spec.antialias_order, spec.antialias_hz, fs=fs_in, output="sos")
        a, _ = sosfilt(sos, a, zi=sosfilt_zi(sos) * a[0])
    a = a[::decimation]
    return a * (1.0 + spec.scale_error) + spec.bias + rng.standard_normal(a.shape) * spec.noise_sigma


@dataclass(frozen=True)
class GpsSpec:
    """GPS along a route: start coordinate (deg), heading (deg from north, clockwise), noise (m)."""

    latitude: float = 48.1374
    longitude: float = 11.5755
    altitude: float = 520.0
    heading_deg: float = 60.0
    curvature_per_m: float = 0.0  # 1/m, constant-curvature route; 0 = straight
    noise_m: float = 1.5
    rate_hz: float = 10.0


def route_position(distance: np.ndarray, spec: GpsSpec) -> tuple[np.ndarray, np.ndarray]:
    """(latitude, longitude) in degrees of the point at ``distance`` metres along the route."""
    s = np.asarray(distance, float)
    h0 = np.radians(spec.heading_deg)
    if spec.curvature_per_m == 0.0:
        north, east = s * np.cos(h0), s * np.sin(h0)
    else:
        k = spec.curvature_per_m
        h = h0 + k * s
        north = (np.sin(h) - np.sin(h0)) / k
        east = -(np.cos(h) - np.cos(h0)) / k
    lat = spec.latitude + np.degrees(north / EARTH_RADIUS_M)
    lon = spec.longitude + np.degrees(east / (EARTH_RADIUS_M * np.cos(np.radians(spec.latitude))))
    return lat, lon


def gps_track(distance: np.ndarray, spec: GpsSpec, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Noisy GPS fixes at the given distances."""
    lat, lon = route_position(distance, spec)
    dn = rng.standard_normal(lat.shape) * spec.noise_m
    de = rng.standard_normal(lat.shape) * spec.noise_m
    lat = lat + np.degrees(dn / EARTH_RADIUS_M)
    lon = lon + np.degrees(de / (EARTH_RADIUS_M * np.cos(np.radians(spec.latitude))))
    return lat, lon
