"""Quarter-car parameter identification from the two suspension accelerations alone (no road truth).

Symbols (the quarter car of roadstream.physics.vehicle, Eq. 3-5 of Qian et al. 2024):

    a_s = zs'', a_u = zu''      sprung / unsprung accelerations, measured (m/s^2)
    d = zs - zu, v = d'          suspension stroke and stroke rate (never measured here)
    Fs(d) = ks_l d + ks_n d^3    spring;  Fd(v) = cs_l v + cs_n sqrt|v| sgn v - cs_a |v|   damper
    kt, mu, ms                   tyre stiffness, unsprung and sprung mass
    subscript 0                  the nominal car (the vehicle file)

What the accelerations can tell, and why:

1. Scale invariance. Multiplying ms, mu, ks_*, cs_* and kt by one common factor leaves every
   acceleration unchanged (all forces scale with the masses). At most the ratios are identifiable;
   the estimators (SCKF, PASCKF, smoother) depend on the ratios only, so nothing is lost.

2. Suspension ratios ks/ms and cs/ms: deterministic, independent of the road. Eq. 3,
   ms a_s = -Fs(d) - Fd(v), involves the suspension only, and d'' = a_s - a_u is measured, so d and v
   follow by integration inside a band [f_lo, f_hi] (the stroke has little content below the body
   mode, ~1 Hz). A least-squares fit of the band-passed a_s on the band-passed nominal forces,

       BP(a_s) = -alpha BP(Fs0(d)) / ms0 - beta BP(Fd0(v)) / ms0,

   gives alpha = (ks/ms)/(ks0/ms0) and beta = (cs/ms)/(cs0/ms0) (the spring's and the damper's
   nonlinear shapes are taken from the vehicle file and scaled as a whole). Measured on P4 (5 seeds,
   tools/identify_vehicle.py): sd 0.3-0.4 % from 30-50 s, 1-2 % from 10 s, the same with paper and
   realistic noise. This is the part the road estimate is sensitive to (P4: cs/ms off by 3 % costs
   ~3 % of segment IRI). The deflection channel is not used: it is sampled without the
   accelerometers' anti-alias filter, and the ~10 ms phase mismatch biases cs/ms by -8 %.

3. Tyre ratios kt/mu and ms/mu: only through a prior on the road. Eq. 5 with Eq. 3 gives, exactly
   (whatever Fs and Fd are), the road acceleration

       zr'' = a_u (1 - w^2/W^2) - r (w^2/W^2) a_s,     W^2 = kt/mu, r = ms/mu, w = 2 pi f

   which is unknown, so W^2 and r are found as the values that make zr'' look like a road: an ISO
   8608 road of waviness 2 has a road-acceleration PSD in time proportional to f^(4 - waviness) at any
   constant speed (speed and class change only its level). The fit minimises the spread of
   log S_zr''(f) f^-(4 - waviness) over [tyre_lo, tyre_hi] Hz, with a free level in every block of
   ``block_s`` seconds (so class and speed changes do not weight the fit). S_zr'' is a quadratic form
   in the measured auto- and cross-spectra, so no road is ever reconstructed. The precision is set by
   the road's own randomness (a random road has a random spectrum): kt/mu with r held, -2 % +- 3 %
   from 30 s, -2 % +- 2 % from 50 s, unusable from 10 s; r itself (free fit) only +- 8 %. A road whose
   waviness is not ``waviness`` biases both. The estimators hardly depend on these two (P4: kt off by
   10 % costs 0.003 of in-band R^2; ms/mu off by 10 % with ks/ms and cs/ms right costs < 0.001).

Normalisation (one parameter must be held, see 1):

* ``hold="mu_ks"`` (default, the "load" model): the unsprung mass and the spring are those of the
  vehicle file (they do not change with load or tyre pressure). Then ms = ms0 / alpha, the damper
  scale is beta / alpha, r = ms / mu0 is known, and only W^2 is fitted (1-D, better conditioned).
  The free 2-D tyre fit is still run, and its r is reported as a consistency check.
* ``hold="mu"``: only mu is held; ms from the free tyre fit's r, ks = alpha ks0 ms/ms0,
  cs = beta cs0 ms/ms0, kt = W^2 mu0. Honest about the spring, but ms is only as good as r.

Assumptions: one uniformly sampled, gap-free record; the tyre stays in contact (linear tyre); the
two accelerometers share one anti-alias filter (it cancels in the suspension fit; its gain is divided
out of the tyre fit when ``antialias_hz`` is given); sensor noise white with a known sigma (it is
subtracted from the spectra); no accelerometer scale error between the channels (a relative scale
error of the two channels biases alpha and beta by about the same amount).

Quality: ``suspension_r2`` (share of the band-passed a_s explained, ~0.998 on simulated drives; a
low value means the suspension model's shape is wrong or a channel is bad), ``tyre_misfit`` (rms of
the log-spectrum residual), jackknife standard errors over time blocks, and ``ok``.

>>> import numpy as np
>>> from roadstream.scenarios import get_scenario, simulate
>>> d = simulate(get_scenario("P4"), seed=3, duration_s=30.0)
>>> res = identify(d.suspension["acc_sprung"], d.suspension["acc_unsprung"], 100.0, d.vehicle, noise_sigma=0.03)
>>> round(res.scales["ms"], 1), res.ok   # truth: ms x 1.2
(1.2, True)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from roadstream.kernels.tyre_spectra import (
    VehicleIdError,
    _fit_r_w2,
    _fit_w2,
    _loo_free,
    _tyre_spectra,
)
from roadstream.physics.vehicle import VehicleParams, damper_monotonic

if TYPE_CHECKING:
    from roadstream.scenarios import Drive

__all__ = ["SuspensionFit", "VehicleIdError", "VehicleIdResult", "identify", "identify_drive", "refill_unsprung",
           "sensor_bias", "suspension_fit", "tyre_fit"]

Hold = Literal["mu_ks", "mu"]
MIN_DURATION_S = 8.0


@dataclass(frozen=True)
class VehicleIdResult:
    """The identified car and how far to trust it.

    ``ratios``: the identifiable set, each relative to the nominal car: ``ks/ms``, ``cs/ms``,
    ``kt/mu``, ``ms/mu`` (1.0 = the vehicle file is right). ``scales``: identified / nominal per
    parameter (``ms``, ``mu``, ``ks``, ``cs``, ``kt``) under ``hold``; ``vehicle`` is the nominal car
    with them applied (ks scales ks_l and ks_n, cs scales cs_l, cs_n and cs_a). ``stderr``: jackknife
    standard errors of the ratios (NaN when there are too few blocks). ``ms_mu_free``: the ms/mu
    ratio of the free 2-D tyre fit (relative to nominal): in ``hold="mu_ks"`` mode a check (it should
    agree with ``ratios["ms/mu"]`` within a few ``stderr["ms/mu_free"]``). ``gated``: the ratios
    not significantly different from 1, kept at the vehicle file's value in ``scales`` and ``vehicle``.
    """

    vehicle: VehicleParams
    scales: dict[str, float]
    ratios: dict[str, float]
    stderr: dict[str, float]
    suspension_r2: float
    tyre_misfit: float
    ms_mu_free: float
    duration_s: float
    hold: str
    ok: bool
    gated: tuple[str, ...] = field(default=())
    notes: tuple[str, ...] = field(default=())
    coefficients: dict[str, float] = field(default_factory=dict)
    coef_stderr: dict[str, float] = field(default_factory=dict)
    sensors: dict[str, float] = field(default_factory=dict)
    damper_model: str = "parametric"  # or "curve" (vehicle.damper_curve holds the identified curve)

    def to_message(self) -> dict[str, Any]:
        """The ``/vehicle/identified`` message: the identified force law (per unit masses), its
        standard errors, the sensors' noise and biases, and the car it implies."""
        return {"ok": self.ok, "duration_s": self.duration_s, "hold": self.hold,
                "coefficients": self.coefficients, "stderr": self.coef_stderr, "sensors": self.sensors,
                "suspension_r2": self.suspension_r2, "damper_model": self.damper_model, "gated": list(self.gated),
                "notes": list(self.notes),
                "vehicle": self.vehicle.to_dict()}


# --------------------------------------------------------------------------------------------- helpers

def _band_weight(f: np.ndarray, lo: float, hi: float, taper: float = 0.5) -> np.ndarray:
    """1 inside [lo, hi], raised-cosine edges of ``taper`` (natural-log units of f) outside, else 0."""
    lf = np.log(np.maximum(f, 1e-12))
    a, b = math.log(lo), math.log(hi)
    w = ((lf >= a) & (lf <= b)).astype(float)
    m = (lf > a - taper) & (lf < a)
    w[m] = 0.5 - 0.5 * np.cos(np.pi * (lf[m] - (a - taper)) / taper)
    m = (lf > b) & (lf < b + taper)
    w[m] = 0.5 + 0.5 * np.cos(np.pi * (lf[m] - b) / taper)
    w[f <= 0] = 0.0
    return w


def _fft_apply(X: np.ndarray, weight: np.ndarray, n: int, integrate: int = 0, fs: float = 100.0) -> np.ndarray:
    """Zero-phase band-pass by FFT, optionally integrated once or twice (1/(i w)^k), of the ``n`` samples whose
    rfft is ``X`` (one rfft serves several filters); ``X`` (n // 2 + 1, ...) may hold several signals in its later
    axes (columns: each as alone, bit for bit)."""
    w = weight if X.ndim == 1 else weight.reshape((-1,) + (1,) * (X.ndim - 1))
    if integrate == 0:  # dividing by (1j om)^0 = 1 + 0j changes nothing
        return np.fft.irfft(X * w, n, axis=0)
    om = 2 * np.pi * np.fft.rfftfreq(n, 1.0 / fs)
    om[0] = 1.0  # weight is 0 there
    d = (1j * om) ** integrate
    return np.fft.irfft(X * w / (d if X.ndim == 1 else d.reshape(w.shape)), n, axis=0)


def _rfft_columns(x: np.ndarray) -> np.ndarray:
    """rfft of each column of ``x`` (n, k): (n // 2 + 1, k), each column bit for bit its own rfft."""
    return np.fft.rfft(np.ascontiguousarray(x.T), axis=1).T


TERMS = ("ks_l", "ks_n", "cs_l", "cs_a", "cs_n")  # the force law's coefficients, each per unit sprung mass


def _regressors(d: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The force law's basis (Eq. 3-4): Fs + Fd = [d, d^3, v, |v|, sqrt|v| sgn v] . [ks_l, ks_n, cs_l, cs_a, cs_n]."""
    return np.stack([d, d**3, v, np.abs(v), np.sqrt(np.abs(v)) * np.sign(v)], axis=1)


def _nominal_theta(p: VehicleParams) -> np.ndarray:
    """The vehicle file's coefficients per unit sprung mass (curves: their parametric fields)."""
    return np.array([p.ks_l, p.ks_n, p.cs_l, p.cs_a, p.cs_n]) / p.ms


def _jackknife(values: Sequence[Any]) -> np.ndarray:
    """Jackknife standard error from leave-one-out estimates (rows)."""
    v = np.asarray(values, float)
    k = v.shape[0]
    if k < 3:
        return np.full(v.shape[1:], np.nan)
    return np.sqrt((k - 1) / k * np.sum((v - v.mean(axis=0)) ** 2, axis=0))


def _check(acc_sprung: np.ndarray, acc_unsprung: np.ndarray, fs: float) -> tuple[np.ndarray, np.ndarray]:
    a_s = np.asarray(acc_sprung, float).ravel()
    a_u = np.asarray(acc_unsprung, float).ravel()
    if a_s.shape != a_u.shape:
        raise VehicleIdError(f"vehicle id: acc_sprung has {a_s.size} samples, acc_unsprung {a_u.size}; they must match")
    if not (np.isfinite(fs) and fs > 0):
        raise VehicleIdError(f"vehicle id: sample rate {fs!r} Hz must be > 0")
    if not (np.all(np.isfinite(a_s)) and np.all(np.isfinite(a_u))):
        raise VehicleIdError("vehicle id: the accelerations contain NaN or inf; pass one gap-free record")
    if a_s.size / fs < MIN_DURATION_S:
        raise VehicleIdError(f"vehicle id: {a_s.size / fs:.1f} s of data; at least {MIN_DURATION_S:.0f} s are needed")
    return a_s, a_u


# ------------------------------------------------------------------------------------ 2. suspension fit

@dataclass(frozen=True)
class SuspensionFit:
    """The force law per unit sprung mass, fitted: ``theta`` = [ks_l, ks_n, cs_l, cs_a, cs_n] / ms
    (:data:`TERMS`), ``stderr`` their jackknife standard errors, ``fixed`` the terms held at the
    vehicle file's value (not significant, or fitted outside their physical range), ``r2`` the
    share of the band-passed sprung acceleration explained, ``resid_sigma`` the residual's rms
    in the noise band (``noise_band``, Hz): the sprung sensor's white noise, scaled to all of
    0..fs/2 (the road's forces are in the model, so what is left is the sensor)."""

    theta: np.ndarray
    stderr: np.ndarray
    fixed: tuple[str, ...]
    r2: float
    resid_sigma: float


def _stroke(a_s: np.ndarray, a_u: np.ndarray, fs: float, w_rec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    dd = a_s - a_u
    dd = dd - dd.mean()
    spec = np.fft.rfft(dd)  # one transform for both
    return _fft_apply(spec, w_rec, dd.size, 2, fs), _fft_apply(spec, w_rec, dd.size, 1, fs)


@dataclass(frozen=True)
class _FitData:
    """What both suspension fits start from: the band weights, the rebuilt stroke and rate, the
    band-passed target, and the edge the FFT's circular wrap spoils."""

    f: np.ndarray
    w_rec: np.ndarray
    w_fit: np.ndarray
    d: np.ndarray
    v: np.ndarray
    y: np.ndarray  # the band-passed sprung acceleration, edges cut
    e: int
    n: int
    a_spec: np.ndarray  # rfft of the centred sprung acceleration (y's, and the noise band's)

    def regress(self, phi: np.ndarray, fs: float, spectra: np.ndarray | None = None) -> np.ndarray:
        """The columns of ``phi`` through the fit band, edges cut (``spectra``: their rfft, if at hand)."""
        spec = _rfft_columns(phi) if spectra is None else spectra
        return np.ascontiguousarray(_fft_apply(spec, self.w_fit, self.n, 0, fs)[self.e:self.n - self.e])


def _fit_data(acc_sprung: np.ndarray, acc_unsprung: np.ndarray, fs: float, band: tuple[float, float],
              reconstruction_band: tuple[float, float], edge_s: float) -> tuple[np.ndarray, _FitData]:
    a_s, a_u = _check(acc_sprung, acc_unsprung, fs)
    n = a_s.size
    f = np.fft.rfftfreq(n, 1.0 / fs)
    w_rec = _band_weight(f, reconstruction_band[0], min(reconstruction_band[1], 0.4 * fs))
    w_fit = _band_weight(f, band[0], min(band[1], 0.3 * fs))
    d, v = _stroke(a_s, a_u, fs, w_rec)
    e = min(round(edge_s * fs), n // 4)  # the FFT's circular wrap spoils the ends
    a_spec = np.fft.rfft(a_s - a_s.mean())
    y = _fft_apply(a_spec, w_rec * w_fit, n, 0, fs)[e:n - e]
    return a_s, _FitData(f, w_rec, w_fit, d, v, y, e, n, a_spec)


def _lstsq_fixed(x: np.ndarray, y: np.ndarray, theta0: np.ndarray, free: np.ndarray) -> np.ndarray:
    """y = -x theta with the entries where ``free`` is False held at theta0."""
    theta = theta0.copy()
    rhs = y + x[:, ~free] @ theta0[~free]
    theta[free] = -np.linalg.lstsq(x[:, free], rhs, rcond=None)[0]
    return theta


def suspension_fit(acc_sprung: np.ndarray, acc_unsprung: np.ndarray, fs: float, nominal: VehicleParams, *,
                   band: tuple[float, float] = (0.8, 20.0), reconstruction_band: tuple[float, float] = (0.25, 40.0),
                   noise_band: tuple[float, float] = (22.0, 38.0), edge_s: float = 2.0, n_blocks: int = 6,
                   gate_sigma: float = 2.0) -> SuspensionFit:
    """The whole force law per unit sprung mass from the two accelerations; module docstring, point 2.

    Eq. 3 divided by ms is linear in the coefficients: a_s = -[d, d^3, v, |v|, sqrt|v| sgn v] . theta.
    The stroke d and its rate v are rebuilt from a_s - a_u over the wide ``reconstruction_band``
    (the nonlinear forces need all of their content); the fit uses ``band`` on both sides (exact for
    the linear terms), whose lower edge stays above where doubly integrated noise and the truncated
    stroke bias the spring. Terms not significantly different from the vehicle file
    (``gate_sigma`` jackknife standard errors) or fitted outside their physical range (ks_n, cs_n < 0,
    a damper force that falls with |v|) are held at the file's value and the rest refitted.
    """
    _, fd = _fit_data(acc_sprung, acc_unsprung, fs, band, reconstruction_band, edge_s)
    return _suspension_fit(fd, fs, nominal, noise_band, n_blocks, gate_sigma)[0]


def _suspension_fit(fd: _FitData, fs: float, nominal: VehicleParams, noise_band: tuple[float, float],
                    n_blocks: int, gate_sigma: float) -> tuple[SuspensionFit, np.ndarray]:
    """:func:`suspension_fit` on its prepared data; also returns the band-passed regressors (edges cut)."""
    f, n, e, y = fd.f, fd.n, fd.e, fd.y
    phi = _regressors(fd.d, fd.v)
    spec = _rfft_columns(phi)  # the fit band's regressors and the noise band's from one transform
    x = fd.regress(phi, fs, spec)
    scale = np.sqrt(np.mean(x**2, axis=0)) + 1e-300  # conditioning: columns of unit rms
    xs = x / scale
    theta0 = _nominal_theta(nominal) * scale
    blocks = np.array_split(np.arange(y.size), max(3, n_blocks))

    def fit(free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        th = _lstsq_fixed(xs, y, theta0, free)
        loo = []
        for b in blocks:
            keep = np.ones(y.size, bool)
            keep[b] = False
            loo.append(_lstsq_fixed(xs[keep], y[keep], theta0, free))
        return th, _jackknife(loo)

    free = np.ones(len(TERMS), bool)
    for _ in range(len(TERMS)):
        th, se = fit(free)
        t = th / scale
        bad = np.zeros(len(TERMS), bool)
        bad[1] = t[1] < 0  # ks_n
        bad[4] = t[4] < 0  # cs_n
        bad[3] = not damper_monotonic(t[2], t[3], t[4])  # a dissipative damper
        z = np.abs(th - theta0) / np.where(se > 0, se, np.inf)
        weak = free & (z < gate_sigma)
        weak[2] = False  # the linear damper is always fitted (it carries the damping)
        weak[0] = False  # and the linear spring
        drop = free & (bad | weak)
        if not drop.any():
            break
        # hold the least significant offending term and refit (one at a time: correlated terms)
        cand = np.where(drop)[0]
        free[cand[np.argmin(np.where(bad[cand], -1.0, z[cand]))]] = False
    resid = y - (-xs @ th)
    r2 = float(1.0 - resid.var() / y.var()) if y.var() > 0 else float("nan")
    # the sensor noise: the fitted model over the noise band, the residual is the sprung sensor's noise
    w_nb = _band_weight(f, noise_band[0], min(noise_band[1], 0.45 * fs), taper=0.05)
    phi_nb = np.ascontiguousarray(_fft_apply(spec, w_nb, n, 0, fs)[e:n - e])
    r_nb = _fft_apply(fd.a_spec, w_nb, n, 0, fs)[e:n - e] + phi_nb @ (th / scale)
    frac = float(np.sum(w_nb**2) / max(w_nb.size - 1, 1))  # the band's share of 0..fs/2
    resid_sigma = float(np.sqrt(np.mean(r_nb**2) / frac)) if frac > 0 else float("nan")
    fixed = tuple(TERMS[i] for i in range(len(TERMS)) if not free[i])
    se_t = np.where(free, se / scale, 0.0)
    return SuspensionFit(th / scale, se_t, fixed, r2, resid_sigma), x


FILL_UNSPRUNG = 2  # the resampler's ``filled`` bit of acc_unsprung (1: acc_sprung)
REFILL_ITERATIONS = 8  # measured on 5 dev cars: ks/ms bias -3.5 % after 3, -2.5 % after 6, -2.1 % after 10
_LAGRANGE6 = np.array([0.05, -0.3, 0.75, 0.75, -0.3, 0.05])  # 6-point Lagrange weights, nodes -3..-1, 1..3, at 0


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """The [start, end) index runs where ``mask`` is True."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist(), strict=True))


def _fill_sigma(a_u: np.ndarray, mask: np.ndarray) -> float:
    """The rms error of a 6-point Lagrange fill of ``a_u`` at a single sample, measured on the samples
    whose stencil holds no filled one (leave one out): the prior size of each fill's error."""
    n = a_u.size
    if n < 20:
        return float("nan")
    offs = (-3, -2, -1, 1, 2, 3)
    idx = np.arange(3, n - 3)
    ok = ~mask[idx]
    for o in offs:
        ok &= ~mask[idx + o]
    idx = idx[ok]
    if idx.size < 10:
        return float("nan")
    pred = sum(w * a_u[idx + o] for w, o in zip(_LAGRANGE6, offs, strict=True))
    return float(np.sqrt(np.mean((a_u[idx] - pred) ** 2)))


def _fill_columns(fd: _FitData, theta: np.ndarray, runs: list[tuple[int, int]], fs: float) -> np.ndarray:
    """Per run of filled unsprung samples, the fit residual a unit error on each of its samples makes
    (linearised about the fitted force law): the error e in a_u is -e in the stroke acceleration, so
    a step -e T in the rate and a ramp in the stroke, through the reconstruction band, the force law's
    slopes, and the fit band. Columns (rows of the fit, edges cut)."""
    n = fd.n
    om = 2 * np.pi * fd.f
    om[0] = 1.0
    imp = np.zeros(n)
    imp[0] = 1.0
    spec = np.fft.rfft(imp) * fd.w_rec
    g1 = np.fft.irfft(spec / (1j * om), n)  # the rate's and the stroke's response to a unit sample at 0
    g2 = np.fft.irfft(spec / (1j * om) ** 2, n)
    d, v = fd.d, fd.v
    f_d = theta[0] + 3.0 * theta[1] * d**2  # dF/dd, dF/dv per unit sprung mass (sqrt term: slope at >= 5 cm/s)
    f_v = theta[2] + theta[3] * np.sign(v) + 0.5 * theta[4] / np.sqrt(np.maximum(np.abs(v), 0.05))
    cols = np.zeros((n, len(runs)))
    for j, (a, b) in enumerate(runs):
        for i in range(a, b):
            cols[:, j] -= f_d * np.roll(g2, i) + f_v * np.roll(g1, i)
    return np.ascontiguousarray(_fft_apply(_rfft_columns(cols), fd.w_fit, n, 0, fs)[fd.e:n - fd.e])


def refill_unsprung(acc_sprung: np.ndarray, acc_unsprung: np.ndarray, fs: float, nominal: VehicleParams,
                    filled: np.ndarray, *, band: tuple[float, float] = (0.8, 20.0), n_blocks: int = 6,
                    gate_sigma: float = 2.0, iterations: int = REFILL_ITERATIONS) -> np.ndarray:
    """``acc_unsprung`` with its filled samples (``filled``: the resampler's bit mask, bit 2) re-estimated
    from the suspension equation: at 100 Hz a_u is nearly white, so an interpolated sample is off by
    ~0.4 of its rms, a step in the rebuilt stroke rate that the suspension fit cannot explain. Fit the
    force law, estimate one error per run of filled samples as the least-squares amplitudes of the
    residual patterns that run makes (:func:`_fill_columns`), shrunk towards 0 by the Lagrange fill's
    own measured error (a ridge: a run the fit cannot see stays as filled), correct, and refit;
    ``iterations`` times. The sprung channel's fills are left as they are (its fill error is ~1 %
    of a_u's)."""
    a_s, a_u = _check(acc_sprung, acc_unsprung, fs)
    mask = (np.asarray(filled).ravel().astype(np.int64) & FILL_UNSPRUNG) > 0
    if mask.shape != a_u.shape:
        raise VehicleIdError(f"vehicle id: filled has {mask.size} samples, the accelerations {a_u.size}")
    runs = _runs(mask)
    if not runs:
        return a_u
    sigma_e = _fill_sigma(a_u, mask)
    a_u = a_u.copy()
    for _ in range(max(int(iterations), 0)):
        _, fd = _fit_data(a_s, a_u, fs, band, (0.25, 40.0), 2.0)
        sf, x = _suspension_fit(fd, fs, nominal, (22.0, 38.0), n_blocks, gate_sigma)
        r = fd.y + x @ sf.theta  # y = -x theta + residual
        j = _fill_columns(fd, sf.theta, runs, fs)
        lam = float(np.mean(r**2) / sigma_e**2) if np.isfinite(sigma_e) and sigma_e > 0 else 0.0
        est = np.linalg.solve(j.T @ j + lam * np.eye(len(runs)), j.T @ r)
        for (a, b), e in zip(runs, est, strict=True):
            a_u[a:b] -= e
    return a_u


CURVE_NODES = (0.02, 0.05, 0.1, 0.2, 0.4, 0.8)  # m/s: the damper curve's nodes per direction (dyno-sheet spacing)


@dataclass(frozen=True)
class DamperCurveFit:
    """The damper as a measured curve would give it, fitted: ``nodes`` (signed stroke rates, m/s,
    0 included) and ``force`` per unit sprung mass (m/s^2) at them, non-decreasing (dissipative);
    the spring's ks_l/ms, ks_n/ms; ``r2`` as :class:`SuspensionFit`."""

    nodes: np.ndarray
    force: np.ndarray
    spring: np.ndarray
    r2: float


def _hat(v: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """Piecewise-linear interpolation weights of v on nodes (linear extrapolation at the ends)."""
    n = nodes.size
    i = np.clip(np.searchsorted(nodes, v, side="right") - 1, 0, n - 2)
    w = (v - nodes[i]) / (nodes[i + 1] - nodes[i])
    h = np.zeros((v.size, n))
    h[np.arange(v.size), i] = 1.0 - w
    h[np.arange(v.size), i + 1] = w
    return h


def damper_curve_fit(acc_sprung: np.ndarray, acc_unsprung: np.ndarray, fs: float, *,
                     band: tuple[float, float] = (0.8, 20.0), reconstruction_band: tuple[float, float] = (0.25, 40.0),
                     edge_s: float = 2.0) -> DamperCurveFit:
    """The damper as a curve (force at :data:`CURVE_NODES` in rebound and compression, within the
    stroke rates the record reaches), with the spring's two terms: for dampers Eq. 3 cannot
    follow (digressive valves, an asymmetry that is not linear in |v|). Linear in the node forces
    (hat functions), fitted as non-decreasing increments outward from F(0) = 0 (bounded least squares)."""
    _, fd = _fit_data(acc_sprung, acc_unsprung, fs, band, reconstruction_band, edge_s)
    return _damper_curve_fit(fd, fs)


def _reduced_lsq(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A (k + 1, k) least-squares problem whose residual norm equals that of ``a`` (m, k) x = ``b`` at every x:
    the Cholesky factor of a'a, and what of |b|^2 it cannot reach in one more row. A bounded solver gives the
    same solution (measured: 1e-13 relative, the same iterations and active set; the columns come scaled to
    unit rms, condition ~20) without the pivoted QR of the tall matrix, which is slow where BLAS threads
    contend (5600 x 14: 150 ms against 3 ms on one thread). ``a``, ``b`` as they are where a'a is singular."""
    try:
        low = np.linalg.cholesky(a.T @ a)
    except np.linalg.LinAlgError:
        return a, b
    if not np.all(np.isfinite(low)):
        return a, b
    from scipy.linalg import solve_triangular

    rb = solve_triangular(low, a.T @ b, lower=True)
    rest = math.sqrt(max(float(b @ b - rb @ rb), 0.0))
    return np.vstack([low.T, np.zeros((1, low.shape[0]))]), np.concatenate([rb, [rest]])


def _damper_curve_fit(fd: _FitData, fs: float, spring: np.ndarray | None = None) -> DamperCurveFit:
    """:func:`damper_curve_fit` on its prepared data; ``spring``: the band-passed [d, d^3] (edges cut), if at
    hand (the suspension fit's first two regressors)."""
    from scipy.optimize import lsq_linear

    d, v, y = fd.d, fd.v, fd.y
    vmax_r, vmax_c = np.quantile(v, 0.998), -np.quantile(v, 0.002)
    pos = [x for x in CURVE_NODES if x < vmax_r] + [max(vmax_r, CURVE_NODES[0])]
    neg = [x for x in CURVE_NODES if x < vmax_c] + [max(vmax_c, CURVE_NODES[0])]
    nodes = np.array([-x for x in neg[::-1]] + [0.0] + pos)
    k0 = len(neg)  # index of v = 0
    hat = _hat(v, nodes)
    # F at node j = sum of the increments between 0 and j (negative side: minus the sum): columns
    m = nodes.size - 1
    inc = np.zeros((nodes.size, m))
    for j in range(nodes.size):
        if j > k0:
            inc[j, k0:j] = 1.0
        elif j < k0:
            inc[j, j:k0] = -1.0
    if spring is None:
        x = fd.regress(np.concatenate([np.stack([d, d**3], 1), hat @ inc], 1), fs)
    else:
        x = np.concatenate([spring, fd.regress(hat @ inc, fs)], 1)
    scale = np.sqrt(np.mean(x**2, axis=0)) + 1e-300
    sol = lsq_linear(*_reduced_lsq(-x / scale, y), bounds=(0.0, np.inf))
    c = sol.x / scale
    resid = y + x @ c
    r2 = float(1.0 - resid.var() / y.var()) if y.var() > 0 else float("nan")
    return DamperCurveFit(nodes, inc @ c[2:], c[:2], r2)


# ------------------------------------------------------------------------------------------ 3. tyre fit
# (the spectra and the fits: roadstream/kernels/tyre_spectra.py)

def tyre_fit(acc_sprung: np.ndarray, acc_unsprung: np.ndarray, fs: float, nominal: VehicleParams, *,
             ms_mu: float | None = None, band: tuple[float, float] = (3.0, 25.0), noise_sigma: float = 0.0,
             waviness: float = 2.0, block_s: float = 5.0, nperseg: int = 128, antialias_hz: float | None = None,
             antialias_order: int = 4) -> tuple[float, float, float]:
    """(ms/mu, kt/mu, misfit), each ratio relative to nominal; see the module docstring, point 3.

    ``ms_mu`` (relative to nominal) fixes r and fits kt/mu alone; None fits both.
    """
    a_s, a_u = _check(acc_sprung, acc_unsprung, fs)
    ts = _tyre_spectra(a_s, a_u, fs, band=band, noise_sigma=noise_sigma, waviness=waviness, block_s=block_s,
                       nperseg=nperseg, antialias_hz=antialias_hz, antialias_order=antialias_order)
    r0, w2_0 = nominal.ms / nominal.mu, nominal.kt / nominal.mu
    if ms_mu is None:
        r, w2, c = _fit_r_w2(ts, r0, w2_0)
        return r / r0, w2 / w2_0, math.sqrt(c)
    w2, c = _fit_w2(ts, ms_mu * r0, w2_0)
    return float(ms_mu), w2 / w2_0, math.sqrt(c)


# -------------------------------------------------------------------------------------------- identify

def sensor_bias(acc_sprung: np.ndarray, acc_unsprung: np.ndarray) -> tuple[float, float]:
    """The accelerometers' biases (m/s^2): a car that stays on the road does not accelerate on
    average, so each channel's mean over the record is its bias (to the road's mean curvature)."""
    return float(np.mean(acc_sprung)), float(np.mean(acc_unsprung))


def _choose_ms_mu(hold: Hold, nominal: VehicleParams, th: np.ndarray, th_se: np.ndarray, th0: np.ndarray, r0: float,
                  r_free: float, se_free: float, gate_sigma: float, max_r_stderr: float, gated: list[str],
                  notes: list[str]) -> tuple[float, float]:
    """ms/mu and its relative standard error under ``hold`` (see :func:`identify`); appends to ``gated``/``notes``."""
    if hold == "mu_ks":
        r = nominal.ks_l / (th[0] * nominal.mu)
        se_r = float(th_se[0] / th[0])
        if abs(th[0] / th0[0] - 1.0) <= gate_sigma * se_r:
            r = r0
            gated.append("ms/mu")
        return r, se_r
    if np.isfinite(se_free) and abs(r_free / r0 - 1.0) <= gate_sigma * se_free:
        gated.append("ms/mu")  # not significantly different from the file's: a random ms/mu error of 4-7 % (the
        return r0, se_free     # free fit's, measured) is worse than none
    if np.isfinite(se_free) and se_free <= max_r_stderr and 0.2 < r_free / r0 < 5.0:
        return r_free, se_free
    gated.append("ms/mu")
    notes.append(f"ms/mu from the tyre fit x {r_free / r0:.3f} (standard error {se_free:.3f}) not used: "
                 "the vehicle file's ms/mu stays")
    return r0, se_free


def _choose_damper(damper: str, fd: _FitData, spring: np.ndarray, fs: float,
                   th: np.ndarray, r2_param: float, ms: float, curve_margin: float, law: dict[str, float],
                   notes: list[str]) -> tuple[tuple[tuple[float, float], ...] | None, float]:
    """The damper's form (Eq. 3, or a measured curve where Eq. 3 cannot follow) and the fit's R^2; may zero
    ``law``'s nonlinear damper terms (a valid parametric stand-in beside a curve)."""
    if damper not in ("auto", "curve"):
        return None, r2_param
    cf = _damper_curve_fit(fd, fs, spring)  # = damper_curve_fit(a_s, a_u, fs, band=the suspension band)
    param_ok = damper_monotonic(th[2], th[3], th[4])
    if not (damper == "curve" or not param_ok or cf.r2 - r2_param > curve_margin):
        return None, r2_param
    curve = tuple((float(v), float(F * ms)) for v, F in zip(cf.nodes, cf.force, strict=True))
    notes.append(f"damper identified as a curve ({cf.nodes.size} nodes): explains {100 * cf.r2:.2f} % "
                 f"of the sprung acceleration, Eq. 3's form {100 * r2_param:.2f} %")
    if not param_ok:  # keep a valid parametric stand-in (linear equivalents) beside the curve
        law.update(cs_a=0.0, cs_n=0.0)
    return curve, cf.r2


def identify(acc_sprung: np.ndarray, acc_unsprung: np.ndarray, fs: float, nominal: VehicleParams, *,
             hold: Hold = "mu", noise_sigma: float | None = None,
             suspension_band: tuple[float, float] = (0.8, 20.0), tyre_band: tuple[float, float] = (3.0, 25.0),
             waviness: float = 2.0, block_s: float = 5.0, antialias_hz: float | None = None,
             gate_sigma: float = 2.0, max_stderr: float = 0.03, max_r_stderr: float = 0.15,
             damper: Literal["auto", "parametric", "curve"] = "auto", curve_margin: float = 0.005,
             filled: np.ndarray | None = None,
             jackknife: Literal["quadratic", "nelder-mead"] = "quadratic") -> VehicleIdResult:
    """Identify the car from ``acc_sprung`` and ``acc_unsprung`` sampled at ``fs`` Hz.

    The whole force law per unit sprung mass (:func:`suspension_fit`: ks_l, ks_n, cs_l, cs_a, cs_n
    over ms, with standard errors), kt/mu and ms/mu from the road acceleration's spectral shape
    (:func:`tyre_fit`), the sprung sensor's noise sigma (the suspension fit's residual above the
    road's band) and both channels' biases. ``nominal``: the vehicle file (the values held where a
    term cannot be told from the data, and the masses' scale). ``noise_sigma``: the accelerometers'
    white-noise sigma (m/s^2); None: the estimated one. ``antialias_hz``: the sensors' common
    4th-order Butterworth anti-alias corner, divided out of the tyre fit (None: not corrected).

    ``hold``: what fixes the scale (only ratios are identifiable). "mu" (default): the unsprung
    mass is the file's; ms/mu from the free tyre fit when it differs from the file's by more than
    ``gate_sigma`` jackknife standard errors and that error is below ``max_r_stderr`` (relative; else
    the file's ms/mu, listed in ``gated``). "mu_ks": the unsprung
    mass and the linear spring are the file's, so ms = ks_l0 / (ks_l/ms) (the "load" model).
    kt/mu within ``gate_sigma`` standard errors of the file's keeps the file's value, and so when
    the free fit contradicts the road prior. ``ok``: the suspension fit explains >= 95 % of the
    band-passed a_s and the standard errors of ks_l/ms and cs_l/ms are below ``max_stderr`` (relative).

    ``damper``: "parametric" is Eq. 3's form; "curve" a measured-curve damper (:func:`damper_curve_fit`);
    "auto" (default) the curve only where Eq. 3's form cannot follow the car: its fit is not
    dissipative, or the curve explains ``curve_margin`` more of the sprung acceleration.

    ``filled``: the resampler's bit mask per sample (1 acc_sprung, 2 acc_unsprung interpolated across a
    short gap); the filled unsprung samples are first re-estimated from the suspension equation
    (:func:`refill_unsprung`). None, or no unsprung bit set: the record is used as it is.

    ``jackknife``: how the free tyre fit's leave-one-out optima (its standard errors, which gate ms/mu)
    are found: "quadratic" (default, :func:`_loo_quadratic`: one local quadratic step each) or
    "nelder-mead" (a full optimisation each, the reference; 2.5x the time of a whole identification).
    """
    if damper not in ("auto", "parametric", "curve"):
        raise VehicleIdError(f"vehicle id: damper {damper!r} unknown; known: 'auto', 'parametric', 'curve'")
    if jackknife not in ("quadratic", "nelder-mead"):
        raise VehicleIdError(f"vehicle id: jackknife {jackknife!r} unknown; known: 'quadratic', 'nelder-mead'")
    if hold not in ("mu_ks", "mu"):
        raise VehicleIdError(f"vehicle id: hold {hold!r} unknown; known: 'mu_ks', 'mu'")
    a_s, a_u = _check(acc_sprung, acc_unsprung, fs)
    duration = a_s.size / fs
    n_blocks = int(min(10, max(3, duration // block_s)))
    bias_s, bias_u = sensor_bias(a_s, a_u)
    notes: list[str] = []
    if filled is not None:
        n_fill = int(np.count_nonzero(np.asarray(filled).ravel().astype(np.int64) & FILL_UNSPRUNG))
        if n_fill:
            a_u = refill_unsprung(a_s, a_u, fs, nominal, filled, band=suspension_band, n_blocks=n_blocks,
                                  gate_sigma=gate_sigma)
            notes.append(f"{n_fill} filled acc_unsprung samples re-estimated from the suspension equation")
    _, fd = _fit_data(a_s, a_u, fs, suspension_band, (0.25, 40.0), 2.0)  # suspension_fit's defaults; the damper
    sf, x_sus = _suspension_fit(fd, fs, nominal, (22.0, 38.0), n_blocks, gate_sigma)  # curve fit reuses both
    th, th_se = sf.theta, sf.stderr
    if not (th[0] > 0 and th[2] > 0):
        raise VehicleIdError(f"vehicle id: suspension fit gave ks_l/ms {th[0]:.4g}, cs_l/ms {th[2]:.4g} 1/s^2, "
                             "1/s: not physical")
    sigma = float(sf.resid_sigma) if noise_sigma is None else float(noise_sigma)
    gated: list[str] = list(sf.fixed)
    th0 = _nominal_theta(nominal)

    ts = _tyre_spectra(a_s, a_u, fs, band=tyre_band, noise_sigma=sigma if np.isfinite(sigma) else 0.0,
                       waviness=waviness, block_s=min(block_s, duration / 4), nperseg=128,
                       antialias_hz=antialias_hz, antialias_order=4)
    r0, w2_0 = nominal.ms / nominal.mu, nominal.kt / nominal.mu
    r_free, w2_free, c_free = _fit_r_w2(ts, r0, w2_0)
    rows_all = np.arange(ts.sss.shape[0])
    groups = np.array_split(rows_all, min(10, rows_all.size)) if rows_all.size >= 3 else []
    subs = [ts.subset(np.setdiff1d(rows_all, g)) for g in groups]  # the jackknife's spectra, each built once
    loo_free = [_loo_free(sub, r0, w2_0, r_free, w2_free, jackknife) for sub in subs]
    se_free = _jackknife(loo_free) / np.array([r_free, w2_free]) if loo_free else np.full(2, np.nan)

    r, se_r = _choose_ms_mu(hold, nominal, th, th_se, th0, r0, r_free, float(se_free[0]), gate_sigma, max_r_stderr,
                            gated, notes)
    w2, c = _fit_w2(ts, r, w2_0)
    loo_w2 = [_fit_w2(sub, r, w2_0)[0] for sub in subs]
    se_w2 = float(_jackknife([[x] for x in loo_w2])[0] / w2) if loo_w2 else float("nan")
    kt_mu = w2
    if not (np.isfinite(se_w2) and abs(w2 / w2_0 - 1) > gate_sigma * se_w2):
        kt_mu = w2_0
        gated.append("kt/mu")
    if hold == "mu_ks" and np.isfinite(se_free[0]) and abs(r_free / r - 1) > 3 * max(se_free[0], 0.02):
        notes.append(f"free tyre fit's ms/mu x {r_free / r0:.3f} disagrees with ks0/(ks/ms) x {r / r0:.3f}: "
                     "the spring or the unsprung mass may differ from the vehicle file, or the road is not of "
                     f"waviness {waviness:g}; kt is kept from the vehicle file")
        if "kt/mu" not in gated:  # the road prior the tyre fit rests on is contradicted: do not use it
            gated.append("kt/mu")
            kt_mu = w2_0

    ms = r * nominal.mu
    law = dict(ks_l=th[0] * ms, ks_n=th[1] * ms, cs_l=th[2] * ms, cs_a=th[3] * ms, cs_n=th[4] * ms)
    curve, r2 = _choose_damper(damper, fd, x_sus[:, :2], fs, th, sf.r2, ms, curve_margin, law, notes)
    vehicle = VehicleParams(ms=ms, mu=nominal.mu, kt=kt_mu * nominal.mu, damper_curve=curve, **law)
    scales = {"ms": ms / nominal.ms, "mu": 1.0, "ks": vehicle.ks_l / nominal.ks_l,
              "cs": vehicle.cs_l / nominal.cs_l, "kt": vehicle.kt / nominal.kt}
    ratios = {"ks/ms": float(th[0] / th0[0]), "cs/ms": float(th[2] / th0[2]), "kt/mu": w2 / w2_0,
              "ms/mu": r / r0}
    stderr = {"ks/ms": float(th_se[0] / th[0]), "cs/ms": float(th_se[2] / th[2]), "kt/mu": se_w2,
              "ms/mu": se_r, "ms/mu_free": float(se_free[0])}
    coefficients = {f"{k}/ms": float(t) for k, t in zip(TERMS, th, strict=True)}
    coefficients.update({"kt/mu": float(w2), "ms/mu": float(r)})
    coef_stderr = {f"{k}/ms": float(e) for k, e in zip(TERMS, th_se, strict=True)}
    coef_stderr.update({"kt/mu": se_w2 * w2, "ms/mu": se_r * r})
    if not r2 >= 0.95:
        notes.append(f"suspension fit explains only {100 * r2:.1f} % of the sprung acceleration")
    needed = ("ks/ms",) if curve is not None else ("ks/ms", "cs/ms")  # a curve damper has no cs_l to pin
    for k in needed:
        if not stderr[k] <= max_stderr:
            notes.append(f"{k} standard error {stderr[k]:.3f} above {max_stderr}")
    ok = r2 >= 0.95 and all(stderr[k] <= max_stderr for k in needed)
    sensors = {"sigma_sprung": sf.resid_sigma, "sigma_used": sigma, "bias_sprung": bias_s, "bias_unsprung": bias_u}
    return VehicleIdResult(vehicle, {k: float(v) for k, v in scales.items()}, ratios, stderr, float(r2),
                           math.sqrt(c), r_free / r0, duration, hold, bool(ok), tuple(gated), tuple(notes),
                           coefficients, coef_stderr, sensors, "parametric" if curve is None else "curve")


def identify_drive(drive: Drive, *, hold: Hold = "mu", seconds: float | None = None,
                   known_noise: bool = False) -> VehicleIdResult:
    """:func:`identify` on a simulated :class:`roadstream.scenarios.Drive` (its told vehicle as nominal).

    Uses only the drive's accelerations and its sensor rate (and with ``known_noise`` its scenario's
    noise sigma; else it is estimated); the road truth and the truth vehicle are never read.
    ``seconds`` uses only the first seconds.
    """
    sus, sc = drive.suspension, drive.scenario
    n = sus["acc_sprung"].size if seconds is None else round(seconds * sc.fs_sensor)
    return identify(sus["acc_sprung"][:n], sus["acc_unsprung"][:n], sc.fs_sensor, drive.vehicle,
                    hold=hold, noise_sigma=sc.noise_sigma if known_noise else None,
                    antialias_hz=None if sc.twin else 40.0)
