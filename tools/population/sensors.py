"""Sensors on the truth, and the input recording (MCAP, v1 input contract) that roadstream reads.

Accelerometers (two channels, sprung and unsprung mass):

    a_meas[k] = scale * LP(a)(t_k) + bias + noise[k],   noise ~ N(0, sigma^2) white

    LP       4th-order Butterworth low-pass at 40 Hz, causal (run on the 1 kHz truth from the start
             of the lead-in, so it is in steady state; its group delay, ~10 ms at low frequencies,
             is in the data as in a real sensor and is NOT compensated anywhere in this harness)
    t_k      k / 100 Hz + acc_phase (a whole number of ms, 0-9, per drive): the samples are in
             general off the 10 ms grid of the chain's resampler
    sigma    0.01 .. 0.05 m/s^2, bias -0.05 .. +0.05 m/s^2, scale 0.98 .. 1.02, per channel

Speed: 50 Hz, at t_k = k / 50 Hz + acc_phase + speed_offset (speed_offset 1-19 ms, so never at an
acceleration instant), the true v(t) plus N(0, 0.02^2) m/s, rounded to 0.01 km/h (as on CAN).

GPS: 10 Hz (phase 0-99 ms), along a straight line from (lat0, lon0) at a random heading,
N(0, 1 m^2) per horizontal axis, altitude 300 m + N(0, 2 m^2); foxglove.LocationFix.

All times are integer ns from ``epoch_ns`` (default 2024-05-01T08:00:00Z); t = 0 s of the truth
is at ``epoch_ns``. No deflection channel (optional in the contract; most cars have none).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy.signal import butter, sosfilt

from .truth import Truth

__all__ = ["EPOCH_NS", "Recording", "SensorSpec", "draw_sensor_spec", "measure", "write_mcap"]

EPOCH_NS = 1_714_550_400 * 1_000_000_000
EARTH_R = 6_371_000.0


@dataclass(frozen=True)
class SensorSpec:
    """The sensors of one drive (drawn by ``draw_sensor_spec``; all fields documented in the module)."""

    sigma_sprung: float = 0.03
    sigma_unsprung: float = 0.03
    bias_sprung: float = 0.0
    bias_unsprung: float = 0.0
    scale_sprung: float = 1.0
    scale_unsprung: float = 1.0
    antialias_hz: float = 40.0
    antialias_order: int = 4
    rate_hz: float = 100.0
    acc_phase_ms: int = 0
    speed_rate_hz: float = 50.0
    speed_offset_ms: int = 7
    speed_sigma: float = 0.02
    gps_rate_hz: float = 10.0
    gps_phase_ms: int = 0
    gps_sigma_m: float = 1.0
    lat0: float = 48.137
    lon0: float = 11.575
    heading_deg: float = 0.0

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


def draw_sensor_spec(rng: np.random.Generator) -> SensorSpec:
    """A random sensor set within the module's ranges."""
    sigma = float(rng.uniform(0.01, 0.05))
    return SensorSpec(
        sigma_sprung=sigma, sigma_unsprung=sigma,
        bias_sprung=float(rng.uniform(-0.05, 0.05)), bias_unsprung=float(rng.uniform(-0.05, 0.05)),
        scale_sprung=float(rng.uniform(0.98, 1.02)), scale_unsprung=float(rng.uniform(0.98, 1.02)),
        acc_phase_ms=int(rng.integers(0, 10)), speed_offset_ms=int(rng.integers(1, 20)),
        gps_phase_ms=int(rng.integers(0, 100)),
        lat0=float(rng.uniform(45.0, 55.0)), lon0=float(rng.uniform(5.0, 15.0)),
        heading_deg=float(rng.uniform(0.0, 360.0)))


@dataclass(frozen=True)
class Recording:
    """What the car's sensors recorded: per channel int64 ns times from epoch_ns and values (SI)."""

    epoch_ns: int
    acc_t_ns: np.ndarray
    acc_sprung: np.ndarray
    acc_unsprung: np.ndarray
    speed_t_ns: np.ndarray
    speed: np.ndarray
    gps_t_ns: np.ndarray
    latitude: np.ndarray
    longitude: np.ndarray
    altitude: np.ndarray
    spec: SensorSpec


def antialias(signal_1khz: np.ndarray, fs: float, spec: SensorSpec) -> np.ndarray:
    """The accelerometers' causal anti-alias low-pass, run from rest at the first sample."""
    sos = butter(spec.antialias_order, spec.antialias_hz, btype="lowpass", fs=fs, output="sos")
    return sosfilt(sos, signal_1khz)


def measure(truth: Truth, spec: SensorSpec, rng: np.random.Generator, duration_s: float,
            epoch_ns: int = EPOCH_NS) -> Recording:
    """Sample ``truth`` from t = 0 to ``duration_s`` through the sensors ``spec`` (noise from ``rng``)."""
    fs = truth.rate_hz
    step = round(fs / spec.rate_hz)
    if abs(fs / spec.rate_hz - step) > 1e-9 or abs(fs / 1000.0 - round(fs / 1000.0)) > 1e-9:
        raise ValueError(f"the truth rate ({fs} Hz) must be a whole multiple of 1 kHz and of the sensor rate")
    ms = round(fs / 1000.0)
    i0 = round(truth.lead_s * fs) + spec.acc_phase_ms * ms  # index of t = acc_phase
    n = math.floor((duration_s - spec.acc_phase_ms / 1000.0) * spec.rate_hz) + 1
    idx = i0 + step * np.arange(n)
    if idx[-1] >= truth.t.size:
        raise ValueError(f"the truth ends at {truth.t[-1]:.3f} s, before the last sample")
    t_s = truth.t[idx]
    out: dict[str, np.ndarray] = {}
    for ch in ("sprung", "unsprung"):
        raw = truth.acc_sprung if ch == "sprung" else truth.acc_unsprung
        lp = antialias(raw, fs, spec)[idx]
        out[ch] = (getattr(spec, f"scale_{ch}") * lp + getattr(spec, f"bias_{ch}")
                   + rng.normal(0.0, getattr(spec, f"sigma_{ch}"), n))
    acc_t_ns = epoch_ns + np.round(t_s * 1e9).astype(np.int64)

    ts = np.arange(0.0, duration_s, 1.0 / spec.speed_rate_hz) + (spec.acc_phase_ms + spec.speed_offset_ms) / 1000.0
    ts = ts[ts <= duration_s]
    v = truth.speed.speed(ts) + rng.normal(0.0, spec.speed_sigma, ts.size)
    v = np.round(v * 3.6 / 0.01) * 0.01 / 3.6
    speed_t_ns = epoch_ns + np.round(ts * 1e9).astype(np.int64)

    tg = np.arange(0.0, duration_s, 1.0 / spec.gps_rate_hz) + spec.gps_phase_ms / 1000.0
    tg = tg[tg <= duration_s]
    xg = truth.speed.distance(tg)
    h = math.radians(spec.heading_deg)
    north = xg * math.cos(h) + rng.normal(0.0, spec.gps_sigma_m, tg.size)
    east = xg * math.sin(h) + rng.normal(0.0, spec.gps_sigma_m, tg.size)
    lat = spec.lat0 + np.degrees(north / EARTH_R)
    lon = spec.lon0 + np.degrees(east / (EARTH_R * math.cos(math.radians(spec.lat0))))
    alt = 300.0 + rng.normal(0.0, 2.0, tg.size)
    return Recording(epoch_ns=int(epoch_ns), acc_t_ns=acc_t_ns, acc_sprung=out["sprung"], acc_unsprung=out["unsprung"],
                     speed_t_ns=speed_t_ns, speed=v, gps_t_ns=epoch_ns + np.round(tg * 1e9).astype(np.int64),
                     latitude=lat, longitude=lon, altitude=alt, spec=spec)


_SCHEMAS = {"/vehicle/suspension": "roadstream.Suspension", "/vehicle/speed": "roadstream.Speed",
            "/vehicle/gps": "foxglove.LocationFix"}


def write_mcap(rec: Recording, path: str | Path, metadata: dict[str, str] | None = None) -> int:
    """Write ``rec`` as an MCAP of the v1 input contract (messages interleaved in time); returns the count.

    Uses roadstream's MCAP writer (I/O only). Nothing about the car goes into the file.
    """
    from roadstream.io.mcap_io import McapJsonWriter

    events: list[tuple[int, int, str, bytes]] = []
    for t, a, u in zip(rec.acc_t_ns.tolist(), rec.acc_sprung.tolist(), rec.acc_unsprung.tolist(), strict=True):
        events.append((t, 0, "/vehicle/suspension", json.dumps({"acc_sprung": a, "acc_unsprung": u}).encode()))
    for t, v in zip(rec.speed_t_ns.tolist(), rec.speed.tolist(), strict=True):
        events.append((t, 1, "/vehicle/speed", json.dumps({"speed": v}).encode()))
    cov = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 4.0]
    for t, la, lo, al in zip(rec.gps_t_ns.tolist(), rec.latitude.tolist(), rec.longitude.tolist(),
                             rec.altitude.tolist(), strict=True):
        events.append((t, 2, "/vehicle/gps", json.dumps({
            "timestamp": {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000}, "frame_id": "gps",
            "latitude": la, "longitude": lo, "altitude": al, "position_covariance": cov,
            "position_covariance_type": 2}).encode()))
    events.sort(key=lambda e: (e[0], e[1]))
    with McapJsonWriter(path, metadata={"tools.population": metadata} if metadata else None) as w:
        return w.write_many(((topic, t, data) for t, _k, topic, data in events), _SCHEMAS)
