"""Online vehicle identification: the car identified after ``first_s``, then again on a sliding
window every ``every_s`` (a load change, worn dampers), switched only on a significant change.

A pure kernel, shared by the stages (pasckf, narx) and the fleet path:

    state, events = online_id_step(params, state, a_s, a_u, nominal)

``events``: ``(offset, result, accepted)`` per identification run inside this batch; ``offset``
counts the batch's samples that came before the run (the car applies from sample ``offset`` on).
Runs happen at counted sample numbers (``first_s``, then every ``every_s``), so processing in
chunks gives the same events at the same samples as one pass.

Hysteresis: a new identification replaces the car in use only when one of ks_l/ms, cs_l/ms or
kt/mu moved by more than ``min_change`` (relative; kt/mu: ``min_change_tyre``) *and* by more
than ``change_sigma`` combined standard errors; small wobbles of the fit never reach the
filters, so the estimate does not jump.

Gaps: NaN runs of up to ``max_fill`` samples are interpolated linearly for the fit; longer gaps
split the window, and the fit uses its longest gap-free stretch (at least
:data:`roadstream.kernels.vehicle_id.MIN_DURATION_S`). A window with no such stretch is skipped
(``result`` None, counted), never an error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from roadstream.kernels.vehicle_id import MIN_DURATION_S, VehicleIdError, VehicleIdResult, identify
from roadstream.physics.vehicle import VehicleParams

__all__ = ["OnlineIdParams", "OnlineIdState", "online_id_init", "online_id_step", "usable_stretch",
           "significant_change"]


@dataclass(frozen=True)
class OnlineIdParams:
    first_s: float = 30.0
    window_s: float = 60.0
    every_s: float = 60.0  # 0: identify once, at first_s
    min_change: float = 0.03
    min_change_tyre: float = 0.05
    change_sigma: float = 3.0
    max_fill: int = 5
    antialias_hz: float | None = 40.0
    noise_sigma: float | None = None  # None: estimated from the data
    fs: float = 100.0

    def __post_init__(self) -> None:
        for name in ("first_s", "window_s", "every_s", "min_change", "min_change_tyre", "change_sigma", "fs"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"online identification: {name} must be a finite number >= 0, got {v!r}")
        if self.first_s > self.window_s:
            raise ValueError(f"online identification: first_s {self.first_s} must not exceed window_s {self.window_s}")

    @property
    def n_first(self) -> int:
        return int(round(self.first_s * self.fs))

    @property
    def n_window(self) -> int:
        return int(round(self.window_s * self.fs))

    @property
    def n_every(self) -> int:
        return int(round(self.every_s * self.fs))


@dataclass(frozen=True)
class OnlineIdState:
    buf: np.ndarray  # (m, 2): the last n_window samples (a_s, a_u), NaN kept
    n: int  # samples seen
    next_at: int  # the sample count at which the next identification runs (-1: never again)
    current: VehicleIdResult | None = None  # the car in use (None: the vehicle file)
    runs: int = 0
    switches: int = 0
    skipped: int = 0  # windows without a usable stretch, or whose fit failed
    history: tuple[tuple[int, bool], ...] = field(default=())  # (sample count, accepted) of the last runs


def online_id_init(params: OnlineIdParams) -> OnlineIdState:
    return OnlineIdState(np.zeros((0, 2)), 0, params.n_first if params.n_first > 0 else -1)


def usable_stretch(acc: np.ndarray, max_fill: int) -> np.ndarray:
    """The longest gap-free stretch of ``acc`` (n, 2), with NaN runs of <= max_fill samples interpolated."""
    bad = ~np.all(np.isfinite(acc), axis=1)
    if not bad.any():
        return acc
    n = acc.shape[0]
    edges = np.diff(np.concatenate([[0], bad.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    long_gap = np.zeros(n, bool)
    out = acc.copy()
    idx = np.arange(n)
    good = ~bad
    for s, e in zip(starts, ends, strict=True):
        if e - s > max_fill or s == 0 or e == n:
            long_gap[s:e] = True
    fill = bad & ~long_gap
    if fill.any() and good.sum() >= 2:
        for c in range(acc.shape[1]):
            m = fill & ~np.isfinite(acc[:, c])  # only the missing values: a measured one stays
            ok = np.isfinite(acc[:, c])
            out[m, c] = np.interp(idx[m], idx[ok], acc[ok, c])
    # longest run without a long gap
    edges = np.diff(np.concatenate([[1], long_gap.astype(np.int8), [1]]))
    rs, re_ = np.flatnonzero(edges == -1), np.flatnonzero(edges == 1)
    if rs.size == 0:
        return out[:0]
    k = int(np.argmax(re_ - rs))
    return out[rs[k]:re_[k]]


def significant_change(new: VehicleIdResult, old: VehicleIdResult, params: OnlineIdParams) -> bool:
    """Hysteresis: has the car moved by more than the thresholds (module docstring)?"""
    for key, thr in (("ks_l/ms", params.min_change), ("cs_l/ms", params.min_change), ("kt/mu", params.min_change_tyre)):
        a, b = new.coefficients.get(key, math.nan), old.coefficients.get(key, math.nan)
        if not (math.isfinite(a) and math.isfinite(b) and b != 0):
            continue
        se = math.hypot(new.coef_stderr.get(key, 0.0) or 0.0, old.coef_stderr.get(key, 0.0) or 0.0)
        se = se if math.isfinite(se) else 0.0
        if abs(a / b - 1.0) > thr and abs(a - b) > params.change_sigma * se:
            return True
    return new.damper_model != old.damper_model


def _run(params: OnlineIdParams, buf: np.ndarray, nominal: VehicleParams) -> VehicleIdResult | None:
    acc = usable_stretch(buf, params.max_fill)
    if acc.shape[0] < MIN_DURATION_S * params.fs:
        return None
    try:
        return identify(acc[:, 0], acc[:, 1], params.fs, nominal, noise_sigma=params.noise_sigma,
                        antialias_hz=params.antialias_hz)
    except (VehicleIdError, np.linalg.LinAlgError, ValueError, FloatingPointError):
        # hostile or broken data (e.g. finite values near 1e300 overflow the FFT, the least squares
        # then fail to converge, or the fit is not a valid car): a skipped window, never a dead stage
        return None


def online_id_step(params: OnlineIdParams, state: OnlineIdState, acc_sprung: np.ndarray, acc_unsprung: np.ndarray,
                   nominal: VehicleParams) -> tuple[OnlineIdState, list[tuple[int, VehicleIdResult | None, bool]]]:
    """Feed one batch; identification runs where the counted samples reach ``next_at``."""
    z = np.stack([np.asarray(acc_sprung, float), np.asarray(acc_unsprung, float)], axis=1)
    buf, n, next_at, current = state.buf, state.n, state.next_at, state.current
    runs, switches, skipped, history = state.runs, state.switches, state.skipped, state.history
    events: list[tuple[int, VehicleIdResult | None, bool]] = []
    w = params.n_window
    pos = 0
    while True:
        take = z.shape[0] - pos if next_at < 0 else min(z.shape[0] - pos, next_at - n)
        if take > 0:
            buf = np.concatenate([buf, z[pos:pos + take]])[-w:] if w > 0 else buf
            n += take
            pos += take
        if next_at < 0 or n < next_at:
            break
        res = _run(params, buf, nominal)
        runs += 1
        accepted = False
        if res is None:
            skipped += 1
        elif res.ok and (current is None or significant_change(res, current, params)):
            current, accepted = res, True
            switches += 1
        events.append((pos, res, accepted))
        history = (history + ((n, accepted),))[-20:]
        next_at = n + params.n_every if params.n_every > 0 else -1
    return OnlineIdState(buf, n, next_at, current, runs, switches, skipped, history), events
