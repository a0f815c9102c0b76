"""The road from Eq. 5 inverted: a linear, car-parameterised estimator that needs no training.

Eq. 5 (with Eq. 3 and 4, whatever the spring and damper are) gives the road exactly:

    mu zu'' = Fs + Fd - kt (zu - zr),   ms zs'' = -Fs - Fd
    =>  zr = zu + (mu zu'' + ms zs'') / kt = zu + (a_u + r a_s) / W^2,   r = ms/mu, W^2 = kt/mu

The NARX's target is this road high-passed in time (2nd-order Butterworth at ``hp_hz``, 0.05 Hz):

    HP(zr) = HP(zu) + HP((a_u + r a_s) / W^2),   HP(zu) = HP(I^2 a_u)

with I^2 a fourth-order double integration (:func:`_filters`): two second-order IIR filters of
the two accelerations. It is the linear core of the NARX's own
structure (feedback 1:2, inputs 0:2), with the car's two ratios instead of trained weights, so it
holds for any car whose (ms/mu, kt/mu) is known (identified online: roadstream.kernels.online_id)
and at any speed, and it cannot saturate or run away. Measured (tools/compare_road_inverse.py):
in-band R^2 0.98-0.99 on P1, P2, P4 and P5 where the NARX gives 0.62-0.98; docs/narx.md.

The output convention is the NARX's: sample k estimates the road at t_{k - delay} (the sensors'
anti-alias filter delays the accelerations by about one 10 ms sample). Non-finite accelerations
are read as 0 (as the NARX does). Pure kernel: ``road_inverse_run(params, state, a_s, a_u, car)``;
chunked processing equals one pass to the bit (compiled sosfilt, bit-identical to scipy's).

Filled samples (issue 13, item 4; the resampler's ``filled`` bit mask, 1 acc_sprung, 2 acc_unsprung,
passed as ``filled=``): at 100 Hz a_u is nearly white, so a missing sample cannot be interpolated (the
6-point fill is off by ~12 m/s^2 rms), and each fill error e is a wheel-velocity step T e that random-
walks in HP(zu) for ~20 s. The suspension closes that path: ms a_s = -Fs(d) - Fd(d') holds at every
sample, so the residual ``a_s + F(d, d')/ms`` of the stroke d = HP(I^2 (a_s - a_u)) and its rate jumps
by ~(dF/dd')/ms T e after a fill error. At the first sample after a run of filled a_u whose predecessor
is measured too (the *anchor*, both channels), the kernel finds the correction delta to the filled a_u
values that puts the residual back to its value just before the run (a 1-D monotone root: the damper is
dissipative) and applies it to the filters' states as if it had been in the input: the wheel velocity is
re-anchored, the position error it had built up removed. The outputs between the fill and the anchor
(normally 2-3 samples) keep the fill's small error. The tyre term keeps the fill (its instantaneous
value matters there, and the fill is the better one). ``law``: the force law per unit sprung mass (ks_l,
ks_n, cs_l, cs_a, cs_n)/ms (:func:`suspension_law`), default the paper's car.
Without ``filled`` (or with no a_u bit set) the output is bit-identical to the plain kernel's.

Measured (scratch scripts of an earlier session, not in the repository; docs/RELIABILITY.md "Gaps and
jitter"): with the car's true force law the
inverse's loss to 2 % null a_u falls from 0.04-0.22 to 0.003-0.005 of in-band R^2 on three of four held-
out cars, but grows on a car with weak compression damping (the correction's noise, sigma_acc / (F' T),
exceeds the fill error there), and with the paper's nominal law instead of the car's it is far worse
than the fill. So it is opt-in (the stage passes ``filled`` and the identified law) until it is gated by
its own accuracy.

Complementary mode (``RoadInverseParams.blend_hz`` > 0 and a ``law``; takes precedence over the anchor mode):
the low frequencies of zu need not come from a_u. zu = zs - d, zs = I^2 a_s (the sprung channel fills well) and
the stroke d from a_s alone through ms a_s = -Fs(d) - Fd(d'), a stable first-order ODE in d (Heun, substepped
where the damper is weak; a non-monotone damper uses its linear part). So HP(zu) = HP(I^2 a_u) +
LP(HP(I^2 (a_s - a_u)) - HP(d_law)), LP = 1 - s^2/(s^2 + 2 zeta w s + w^2) at ``blend_hz``, the correction
high-passed at BLEND_LO_HZ: a fill error's walk E leaves only its part above the crossover. The correction
opens at the first filled a_u (``blend_always``: at the first sample) and ramps in over BLEND_RAMP_S. Measured
offline on dev cars 600000/600001 (``tools/offline_studies.py inverse``: the resampler's filled output, the car's
identified law): see docs/RELIABILITY.md. Off (blend_hz 0 or no law) it is the plain kernel, bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numba as nb
import numpy as np
from scipy.signal import bilinear, butter

from roadstream.kernels.sos import sosfilt_fast

__all__ = ["RoadInverseParams", "RoadInverseState", "road_inverse_init", "road_inverse_run", "suspension_law"]

BIT_SPRUNG, BIT_UNSPRUNG = 1, 2  # the resampler's ``filled`` bits
MAX_PENDING = 32  # samples from a filled run's start within which its anchor must come (else not corrected)
DELTA_BOUND = 1000.0  # m/s^2: the correction is searched within +- this (a road's a_u stays far inside)
Law = tuple[float, float, float, float, float]


@dataclass(frozen=True)
class RoadInverseParams:
    hp_hz: float = 0.05
    fs: float = 100.0
    blend_hz: float = 0.0  # the complementary mode's crossover (0: off): below it zu = zs - d(a_s, law)
    blend_always: bool = False  # the complementary mode from the first sample, not from the first filled a_u

    def __post_init__(self) -> None:
        if not (math.isfinite(self.hp_hz) and 0 < self.hp_hz < 0.5 * self.fs and math.isfinite(self.fs)):
            raise ValueError(f"road inverse: hp_hz {self.hp_hz!r} must lie in (0, fs/2), fs {self.fs!r}")
        b = self.blend_hz
        if not (math.isfinite(b) and (b == 0 or self.hp_hz < b < 0.25 * self.fs)):
            raise ValueError(f"road inverse: blend_hz {b!r} must be 0 (off) or lie in (hp_hz, fs/4)")


@dataclass(frozen=True)
class RoadInverseState:
    zi: np.ndarray  # (sections, 2, 2): the low-pass of a_u and the high-pass of the tyre term
    # gap-aware mode only (``filled`` given): the stroke filters' states (1, 2, 2: rate, stroke), the
    # suspension residual at the last sample, and the open filled run (residual before it, its a_u mask)
    stroke: np.ndarray | None = None  # (2, 3): the last two samples' (a_s, a_s - a_u, stroke)
    pending: tuple[Any, np.ndarray, bool] | None = None  # open run: (reference, a_u mask, last sample clean)
    stroke_zi: np.ndarray | None = None  # (1, 2): the stroke filter's state
    # complementary mode only (``blend_hz`` > 0 and a law): the law's stroke (d, a_s at the last sample), the
    # samples since the gate opened (-1: shut); the states of HP I^2 (a_s - a_u), HP of the law's stroke and
    # the crossover low-pass with its 0.1 Hz high-pass (4, 2)
    blend: tuple[np.ndarray, np.ndarray] | None = None


@lru_cache(maxsize=8)
def _filters(hp_hz: float, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """(HP(zu) from a_u, HP of the tyre term): one biquad each.

    The double integral of a_u is Numerov's (Stormer's) rule, x_k - 2 x_{k-1} + x_{k-2} =
    T^2 (a_k + 10 a_{k-1} + a_{k-2}) / 12, fourth-order accurate: its gain at 10 Hz, 100 Hz
    sampling, is 1.0006 (the trapezoid's, i.e. the bilinear 1/s^2, 0.935). Its double pole at
    z = 1 cancels the high-pass's double zero, which leaves one stable biquad."""
    hp = butter(2, hp_hz, "high", fs=fs, output="sos")
    b, a = hp[0, :3], hp[0, 3:]
    g = b[0]  # b = g [1, -2, 1]
    t2 = 1.0 / (fs * fs)
    zu = np.array([[g * t2 / 12.0, 10.0 * g * t2 / 12.0, g * t2 / 12.0, a[0], a[1], a[2]]])
    return zu, hp


@lru_cache(maxsize=8)
def _stroke_filter(hp_hz: float, fs: float) -> np.ndarray:
    """HP(I^2 x) of the stroke acceleration x = a_s - a_u, Numerov's rule as zu (no drift from the biases)."""
    zu, _ = _filters(hp_hz, fs)
    return zu


BLEND_ZETA = 1.0 / math.sqrt(2.0)  # the crossover's damping (complementary pair, see _blend_filters)
STROKE_BOUND = 1.0  # m: the law's stroke is held within +- this (hostile input never overflows the state)
ACC_BOUND = 1.0e4  # m/s^2: the complementary terms read the accelerations clipped to +- this
MAX_SUBSTEPS = 16
BLEND_LO_HZ = 0.03  # the correction is high-passed here (the a_s bias's double integral is no wheel motion;
# 0.01 leaves a step where the gate opens, 0.1 more of the walk: tests/kernels/test_road_inverse.py's drive)
BLEND_RAMP_S = 2.0  # once on, the correction's weight ramps 0 -> 1 over this (no step where it starts)


@lru_cache(maxsize=8)
def _blend_low_pass(fs: float, blend_hz: float) -> np.ndarray:
    """The crossover low-pass LP = 1 - HP, HP = s^2 / (s^2 + 2 zeta w s + w^2) (bilinear, prewarped): the
    high-pass's double zero at DC keeps a fill error's random walk (position PSD ~ f^-4) flat below the
    crossover, and LP + HP = 1 exactly (the bilinear map keeps the identity), so no band is lost."""
    w = 2.0 * fs * math.tan(math.pi * blend_hz / fs)
    b, a = bilinear([1.0, 0.0, 0.0], [1.0, 2.0 * BLEND_ZETA * w, w * w], fs)
    lp = np.array([np.concatenate([a - b, a])]) / a[0]
    return np.concatenate([lp, butter(2, BLEND_LO_HZ, "high", fs=fs, output="sos")])


@nb.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def _rate(law: np.ndarray, a: float, d: float) -> float:  # pragma: no cover - compiled
    """The stroke rate v with Fd(v) = -a - Fs(d): Fd = cs_l v + cs_a |v| + cs_n sign(v) sqrt|v| inverted
    (monotone: cs_l -+ cs_a > 0, cs_n >= 0; checked by the caller), per unit sprung mass."""
    r = -a - (law[0] * d + law[1] * d * d * d)
    c = law[2] + law[3] if r >= 0 else law[2] - law[3]
    ar = abs(r)
    u = 2.0 * ar / (law[4] + math.sqrt(law[4] * law[4] + 4.0 * c * ar)) if ar > 0 else 0.0
    return u * u if r >= 0 else -u * u


@nb.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")
def _law_stroke(law: np.ndarray, a_s: np.ndarray, d: float, a0: float, m: int):  # pragma: no cover - compiled
    """The stroke d(t) of ms a_s = -Fs(d) - Fd(d'), a stable first-order ODE driven by a_s: Heun's rule in m
    substeps per sample (a_s linear between samples). Returns (d at each sample, d, a_s at the last)."""
    n = a_s.size
    out = np.empty(n)
    h = 1.0 / m
    for k in range(n):
        a1 = a_s[k]
        for j in range(m):
            aa = a0 + (a1 - a0) * (j * h)
            ab = a0 + (a1 - a0) * ((j + 1) * h)
            v1 = _rate(law, aa, d)
            dp = min(max(d + law[5] * h * v1, -STROKE_BOUND), STROKE_BOUND)
            v2 = _rate(law, ab, dp)
            d = min(max(d + 0.5 * law[5] * h * (v1 + v2), -STROKE_BOUND), STROKE_BOUND)
        out[k] = d
        a0 = a1
    return out, d, a0


def _ode_law(law: Law, fs: float) -> tuple[np.ndarray, int]:
    """:func:`_ode_law_of`, memoised (the same law every batch; the signs in the key keep -0.0 apart from 0.0).
    The packed array is shared: :func:`_law_stroke` only reads it."""
    return _ode_law_cached(law, fs, tuple(math.copysign(1.0, x) for x in law))


@lru_cache(maxsize=16)
def _ode_law_cached(law: Law, fs: float, _signs: tuple[float, ...]) -> tuple[np.ndarray, int]:
    return _ode_law_of(law, fs)


def _ode_law_of(law: Law, fs: float) -> tuple[np.ndarray, int]:
    """(the packed law (ks_l, ks_n, cs_l, cs_a, cs_n, T), substeps) for :func:`_law_stroke`. A damper that is not
    monotone (cs_l -+ cs_a <= 0 or cs_n < 0) is replaced by its linear part, a negative ks_n dropped."""
    ks_l, ks_n, cs_l, cs_a, cs_n = law
    if not (cs_l - abs(cs_a) > 0 and cs_n >= 0):
        cs_a, cs_n = 0.0, 0.0
    ks_n = max(ks_n, 0.0)
    stiff = max(ks_l, 0.0) / (cs_l - abs(cs_a))  # the ODE's pole (1/s) where the damper is weakest
    m = int(min(MAX_SUBSTEPS, max(1, math.ceil(2.0 * stiff / fs))))  # h * pole <= 0.5
    return np.array([ks_l, ks_n, cs_l, cs_a, cs_n, 1.0 / fs]), m


def suspension_law(source: Any = None) -> Law:
    """(ks_l, ks_n, cs_l, cs_a, cs_n) per unit sprung mass from a VehicleIdResult (its coefficients), a
    VehicleParams, a mapping with the ``ks_l/ms``... keys, or None (the paper's car)."""
    from roadstream.physics.vehicle import VehicleParams

    coef = getattr(source, "coefficients", None)
    if source is None:
        source = VehicleParams()
    if coef is None and isinstance(source, dict):
        coef = source
    if coef is not None:
        law = tuple(float(coef[f"{k}/ms"]) for k in ("ks_l", "ks_n", "cs_l", "cs_a", "cs_n"))
    else:
        ms = float(source.ms)
        law = tuple(float(getattr(source, k)) / ms for k in ("ks_l", "ks_n", "cs_l", "cs_a", "cs_n"))
    if not all(math.isfinite(x) for x in law) or law[2] <= 0:
        raise ValueError(f"road inverse: suspension law (ks_l, ks_n, cs_l, cs_a, cs_n)/ms must be finite "
                         f"with cs_l > 0, got {law!r}")
    return law  # type: ignore[return-value]


def _force(law: Law, d: float, v: float) -> float:
    ks_l, ks_n, cs_l, cs_a, cs_n = law
    av = abs(v)
    return ks_l * d + ks_n * d ** 3 + cs_l * v + cs_a * av + cs_n * math.copysign(math.sqrt(av), v)


def road_inverse_init(params: RoadInverseParams) -> RoadInverseState:
    zu, _ = _filters(params.hp_hz, params.fs)
    return RoadInverseState(np.zeros((zu.shape[0], 2, 2)))


def road_inverse_run(params: RoadInverseParams, state: RoadInverseState, acc_sprung: np.ndarray,
                     acc_unsprung: np.ndarray, car: tuple[float, float], filled: np.ndarray | None = None,
                     law: Law | None = None) -> tuple[RoadInverseState, np.ndarray]:
    """(new state, HP(zr) estimates): ``car`` = (ms/mu, kt/mu) of the car driven. ``filled``: the
    resampler's per-sample bit mask (None: the plain kernel); ``law``: see :func:`suspension_law`."""
    r, w2 = car
    if not (math.isfinite(r) and math.isfinite(w2) and r > 0 and w2 > 0):
        raise ValueError(f"road inverse: car (ms/mu, kt/mu) must be finite and > 0, got {car!r}")
    a_s = np.asarray(acc_sprung, float)  # non-finite -> 0 (np.nan_to_num's values, for less per call)
    a_s = np.where(np.isfinite(a_s), a_s, 0.0)
    a_u = np.asarray(acc_unsprung, float)
    a_u = np.where(np.isfinite(a_u), a_u, 0.0)
    zu, hp = _filters(params.hp_hz, params.fs)
    if params.blend_hz > 0 and law is not None:
        return _run_blend(params, state, a_s, a_u, car, None if filled is None else _bits(filled, a_s.size), law)
    if filled is None:
        y_zu, zi_zu = sosfilt_fast(zu, a_u, state.zi[:, :, 0])
        y_hp, zi_hp = sosfilt_fast(hp, (a_u + r * a_s) / w2, state.zi[:, :, 1])
        return RoadInverseState(np.stack([zi_zu, zi_hp], axis=2)), y_zu + y_hp
    return _run_gap_aware(params, state, a_s, a_u, car, _bits(filled, a_s.size),
                          suspension_law(None) if law is None else law)


def _bits(filled: np.ndarray, n: int) -> np.ndarray:
    f = np.asarray(filled, float)
    if f.shape != (n,):
        raise ValueError(f"road inverse: filled has shape {f.shape}, the accelerations {n} samples")
    return np.where(np.isfinite(f), f, 0.0).astype(np.int64) & (BIT_SPRUNG | BIT_UNSPRUNG)


class _Gap:
    """The gap-aware pass over one batch: the filters run in stretches, corrected at each anchor.

    The stroke rate at sample m is read one sample late, from the Numerov stroke and the stroke
    acceleration around it, v_m = (d_{m+1} - d_{m-1}) / 2T - T (x_{m+1} - x_{m-1}) / 12 (error
    0.3 % at 10 Hz, where the trapezoid rule's is 3 % and the residual would follow the wheel hop)."""

    def __init__(self, params: RoadInverseParams, state: RoadInverseState, a_s: np.ndarray, a_u: np.ndarray,
                 car: tuple[float, float], law: Law) -> None:
        self.zu, self.hp = _filters(params.hp_hz, params.fs)
        self.sd = _stroke_filter(params.hp_hz, params.fs)
        self.t = 1.0 / params.fs
        self.a_u, self.law = a_u, law
        self.tyre = (a_u + car[0] * a_s) / car[1]
        hist = state.stroke if state.stroke is not None else np.zeros((2, 3))  # last two (a_s, x, d)
        self.a_s = np.concatenate([hist[:, 0], a_s])  # index m + 2 holds the batch's sample m
        self.x = np.concatenate([hist[:, 1], a_s - a_u])
        self.d = np.concatenate([hist[:, 2], np.zeros(a_s.size)])
        zi = state.zi
        szi = state.stroke_zi if state.stroke_zi is not None else np.zeros((1, 2))
        self.z = [zi[:, :, 0].copy(), zi[:, :, 1].copy(), szi.copy()]
        self.y = np.empty(a_s.size)

    def run(self, i0: int, i1: int) -> None:
        if i1 <= i0:
            return
        y_zu, self.z[0] = sosfilt_fast(self.zu, self.a_u[i0:i1], self.z[0])
        y_hp, self.z[1] = sosfilt_fast(self.hp, self.tyre[i0:i1], self.z[1])
        self.d[i0 + 2:i1 + 2], self.z[2] = sosfilt_fast(self.sd, self.x[i0 + 2:i1 + 2], self.z[2])
        self.y[i0:i1] = y_zu + y_hp

    def rate(self, m: int) -> float:
        """The stroke rate at batch sample m (needs m + 1 run)."""
        i = m + 2
        t = self.t
        return float((self.d[i + 1] - self.d[i - 1]) / (2 * t) - t * (self.x[i + 1] - self.x[i - 1]) / 12)

    def ref(self, m: int) -> tuple[float, float, float]:
        """(a_s, d, v) at batch sample m: the residual's reference before a run that starts at m + 1."""
        return float(self.a_s[m + 2]), float(self.d[m + 2]), self.rate(m)

    def anchor(self, k: int, ref: tuple[float, float, float], pattern: np.ndarray) -> None:
        """Sample k + 1 run, k and k + 1 measured: correct the filled run ``pattern`` (its a_u mask from its
        start to k + 1) so that the residual at k equals the one before the run (``ref``)."""
        t, law = self.t, self.law
        z0 = np.zeros((1, 2))
        pu, zu_p = sosfilt_fast(self.zu, pattern, z0)
        pd, zd_p = sosfilt_fast(self.sd, pattern, z0)
        pp = np.concatenate([[0.0, 0.0], pattern])
        pdd = np.concatenate([[0.0, 0.0], pd])
        # a_u + delta pattern: x - delta pattern, d - delta pd (both linear in delta)
        g_ref = pdd[2] / (2 * t) - t * pp[2] / 12  # the reference's rate reads the run's first sample
        g_v = (pdd[-1] - pdd[-3]) / (2 * t) - t * (pp[-1] - pp[-3]) / 12
        g_d = float(pdd[-2])
        a_r, d_r, v_r = ref
        a, d, v = float(self.a_s[k + 2]), float(self.d[k + 2]), self.rate(k)

        def g(delta: float) -> float:
            after = a + _force(law, d - delta * g_d, v - delta * g_v)
            return after - a_r - _force(law, d_r, v_r - delta * g_ref)

        lo, hi = -DELTA_BOUND, DELTA_BOUND
        if not (g(lo) >= 0 >= g(hi)):
            return  # no root inside the bound (a broken law or input): not corrected
        for _ in range(60):  # bisection: the damper is dissipative, so g decreases with delta
            mid = 0.5 * (lo + hi)
            if g(mid) > 0:
                lo = mid
            else:
                hi = mid
        delta = 0.5 * (lo + hi)
        self.y[k + 1] += delta * float(pu[-1])
        self.z[0] = self.z[0] + delta * zu_p
        self.z[2] = self.z[2] - delta * zd_p
        self.d[k + 2:k + 4] -= delta * pd[-2:]

    def state(self, pending: Any) -> RoadInverseState:
        return RoadInverseState(np.stack([self.z[0], self.z[1]], axis=2),
                                np.stack([self.a_s[-2:], self.x[-2:], self.d[-2:]], axis=1), pending,
                                self.z[2].copy())


def _run_gap_aware(params: RoadInverseParams, state: RoadInverseState, a_s: np.ndarray, a_u: np.ndarray,
                   car: tuple[float, float], bits: np.ndarray,
                   law: Law) -> tuple[RoadInverseState, np.ndarray]:
    """Runs of filled a_u: opened at their first sample j (the reference read at j - 1 once j is run), closed
    at the anchor A, the first sample with A - 1 and A measured on both channels (corrected there)."""
    n = a_s.size
    run = _Gap(params, state, a_s, a_u, car, law)
    ufill = (bits & BIT_UNSPRUNG) > 0
    both = np.concatenate([[state.pending is None or state.pending[2]], bits == 0])  # index m + 1: sample m
    anchors = np.flatnonzero(both[1:] & both[:-1])  # sample A with A - 1 and A measured
    starts = np.flatnonzero(ufill)
    pending, pos = state.pending, 0
    while pos < n:
        if pending is None:
            i = int(np.searchsorted(starts, pos))
            j = int(starts[i]) if i < starts.size else n
            run.run(pos, min(j + 1, n))
            if j >= n:
                break
            pending, pos = (run.ref(j - 1), np.ones(1), False), j + 1
            continue
        ref, pat, _ = pending
        i = int(np.searchsorted(anchors, pos))
        k = int(anchors[i]) if i < anchors.size else n
        if ref is not None:
            pat = np.concatenate([pat, ufill[pos:min(k + 1, n)].astype(float)])
            if pat.size >= MAX_PENDING:  # no anchor in time: this run stays as filled
                ref, pat = None, np.zeros(0)
        run.run(pos, min(k + 1, n))
        if k >= n:  # the run continues into the next batch
            pending = (ref, pat, bool(bits[-1] == 0))
            break
        if ref is not None:
            run.anchor(k - 1, ref, pat)
        pending, pos = None, k + 1
    return run.state(pending), run.y


def _run_blend(params: RoadInverseParams, state: RoadInverseState, a_s: np.ndarray, a_u: np.ndarray,
               car: tuple[float, float], bits: np.ndarray | None, law: Law) -> tuple[RoadInverseState, np.ndarray]:
    """The complementary mode: HP(zu) = HP(I^2 a_u) + LP(HP(I^2 (a_s - a_u)) - HP(d_law)), i.e. zu from a_u above
    the crossover and zs - d_law below it; d_law is the law's stroke driven by a_s. The plain kernel's output
    plus the low-passed difference of the two strokes, so a fill error E in I^2 a_u leaves HP_blend(E). Off
    (the plain output, the terms still run) until the first filled a_u unless ``blend_always``."""
    r, w2 = car
    zu, hp = _filters(params.hp_hz, params.fs)
    sd, lp = _stroke_filter(params.hp_hz, params.fs), _blend_low_pass(params.fs, params.blend_hz)
    y_zu, zi_zu = sosfilt_fast(zu, a_u, state.zi[:, :, 0])
    y_hp, zi_hp = sosfilt_fast(hp, (a_u + r * a_s) / w2, state.zi[:, :, 1])
    y = y_zu + y_hp
    if state.blend is None:  # ode: (d, a_s) at the last sample, and the samples since the gate opened (-1: shut)
        ode, zb = np.array([0.0, 0.0, 0.0 if params.blend_always else -1.0]), np.zeros((4, 2))
    else:
        ode, zb = state.blend
    if a_s.size == 0:
        return RoadInverseState(np.stack([zi_zu, zi_hp], axis=2), blend=(ode, zb)), y
    cs, cu = np.clip(a_s, -ACC_BOUND, ACC_BOUND), np.clip(a_u, -ACC_BOUND, ACC_BOUND)
    packed, m = _ode_law(law, params.fs)
    d_law, d_end, a_end = _law_stroke(packed, cs, float(ode[0]), float(ode[1]), m)
    d_acc, z0 = sosfilt_fast(sd, cs - cu, zb[0:1])
    d_hp, z1 = sosfilt_fast(hp, d_law, zb[1:2])
    c, z2 = sosfilt_fast(lp, d_acc - d_hp, zb[2:4])
    since = float(ode[2])
    if since < 0:  # shut: opens at the first filled a_u
        hit = np.flatnonzero((bits & BIT_UNSPRUNG) > 0) if bits is not None else np.zeros(0, np.int64)
        k = np.arange(a_s.size, dtype=float) - (hit[0] if hit.size else a_s.size)
    else:
        k = since + 1.0 + np.arange(a_s.size, dtype=float)
    w = np.clip(k / (BLEND_RAMP_S * params.fs), 0.0, 1.0)
    y = np.where(k >= 0, y + w * c, y)
    blend = (np.array([d_end, a_end, k[-1] if k[-1] >= 0 else -1.0]), np.concatenate([z0, z1, z2]))
    return RoadInverseState(np.stack([zi_zu, zi_hp], axis=2), blend=blend), y
