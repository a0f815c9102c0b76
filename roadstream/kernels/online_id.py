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
(``result`` None, counted), never an error. ``filled`` (the resampler's bit mask per sample: 1
acc_sprung, 2 acc_unsprung interpolated across a short gap), when given, goes with the samples to the
fit, together with the samples interpolated here, and the fit re-estimates the filled unsprung
samples from the suspension equation (:func:`roadstream.kernels.vehicle_id.refill_unsprung`); at
100 Hz a filled a_u sample is off by ~0.4 of its rms, enough to make the fit refuse the window.
Without it (or with no sample flagged), the fit is the same as before.

Off the tick (``apply_delay_s`` > 0): a run that falls due at sample n is handed to a background
worker (one daemon thread, shared by every stage) and its result is applied at sample
n + apply_delay, where the kernel takes it (waiting only if it is not done by then, computing it
itself where no worker has it, e.g. after a resume from a snapshot). The state keeps the pending
runs as plain data ((apply_at, window copy)), so the events do not depend on timing, chunking or
thread scheduling. ``apply_delay_s`` 0: computed and applied at n, as before.

Memo: the stages that identify (narx, pasckf, smoother) see the same accelerations at the same
counted samples; :func:`identify_memo` keeps the last few outcomes, keyed by the inputs (a digest
of the window's bytes, the car, the settings), so the second stage gets the first one's result
(the same object) instead of identifying the same window again.
"""

from __future__ import annotations

import hashlib
import math
import os
import queue
import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from concurrent.futures import Future
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from roadstream.kernels.vehicle_id import MIN_DURATION_S, VehicleIdError, VehicleIdResult, identify
from roadstream.kernels.window import append_tail as _append_tail
from roadstream.physics.vehicle import VehicleParams

__all__ = ["OnlineIdParams", "OnlineIdState", "identify_memo", "memo_clear", "online_id_init", "online_id_step",
           "usable_stretch", "significant_change"]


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
    apply_delay_s: float = 0.0  # > 0: computed in the background, applied this much after the run falls due

    def __post_init__(self) -> None:
        for name in ("first_s", "window_s", "every_s", "min_change", "min_change_tyre", "change_sigma", "fs",
                     "apply_delay_s"):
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

    @property
    def n_delay(self) -> int:
        return int(round(self.apply_delay_s * self.fs))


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
    pending: tuple[tuple[Any, ...], ...] = field(default=())  # (apply_at, window copy[, its filled bits]): runs not
    # yet applied
    fbuf: np.ndarray | None = None  # the filled bits of buf's rows (None: no ``filled`` given yet)


def online_id_init(params: OnlineIdParams) -> OnlineIdState:
    return OnlineIdState(np.zeros((0, 2)), 0, params.n_first if params.n_first > 0 else -1)


def usable_stretch(acc: np.ndarray, max_fill: int) -> np.ndarray:
    """The longest gap-free stretch of ``acc`` (n, 2), with NaN runs of <= max_fill samples interpolated."""
    return _usable(acc, max_fill)[0]


def _usable(acc: np.ndarray, max_fill: int) -> tuple[np.ndarray, int, np.ndarray | None]:
    """:func:`usable_stretch`, its first row's index in ``acc``, and the filled bits (1 column 0, 2 column 1) of
    the values interpolated here, over the stretch (None: none)."""
    bad = ~np.all(np.isfinite(acc), axis=1)
    if not bad.any():
        return acc, 0, None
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
    bits = np.zeros(n, np.int64)
    if fill.any() and good.sum() >= 2:
        for c in range(acc.shape[1]):
            m = fill & ~np.isfinite(acc[:, c])  # only the missing values: a measured one stays
            ok = np.isfinite(acc[:, c])
            out[m, c] = np.interp(idx[m], idx[ok], acc[ok, c])
            bits[m] |= 1 << c
    # longest run without a long gap
    edges = np.diff(np.concatenate([[1], long_gap.astype(np.int8), [1]]))
    rs, re_ = np.flatnonzero(edges == -1), np.flatnonzero(edges == 1)
    if rs.size == 0:
        return out[:0], 0, None
    k = int(np.argmax(re_ - rs))
    sl = slice(int(rs[k]), int(re_[k]))
    return out[sl], sl.start, bits[sl] if bits[sl].any() else None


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


# ------------------------------------------------------------------ the memo and the background worker

MEMO_SIZE = 8  # outcomes kept (each stage has at most a run or two in flight)
_ID_ERRORS = (VehicleIdError, np.linalg.LinAlgError, ValueError, FloatingPointError)
_lock = threading.Lock()
_memo: OrderedDict[Hashable, Future[VehicleIdResult]] = OrderedDict()  # done, or in flight on the worker
_jobs: queue.SimpleQueue[tuple[Hashable, Future[VehicleIdResult], Callable[[], VehicleIdResult]]] | None = None
_worker_pid: int | None = None


def _key(acc: np.ndarray, fs: float, nominal: VehicleParams, noise_sigma: float | None,
         antialias_hz: float | None, filled: np.ndarray | None = None) -> Hashable:
    data = np.ascontiguousarray(acc, dtype=float)
    digest = hashlib.blake2b(data.data, digest_size=20).digest()
    car: Hashable = nominal
    try:
        hash(nominal)
    except TypeError:  # an unhashable car (a list somewhere in it): its text
        car = repr(nominal)
    key: tuple[Hashable, ...] = (digest, data.shape, float(fs), car, noise_sigma, antialias_hz)
    if filled is not None:  # the same samples with other fills flagged are another fit
        bits = np.ascontiguousarray(filled, dtype=np.int64)
        key += (hashlib.blake2b(bits.data, digest_size=20).digest(),)
    return key


def _identify_fn(acc: np.ndarray, fs: float, nominal: VehicleParams, noise_sigma: float | None,
                 antialias_hz: float | None, filled: np.ndarray | None = None) -> Callable[[], VehicleIdResult]:
    err = np.geterr()  # the caller's floating-point error handling, also on the worker (numpy's is per thread)

    def fn() -> VehicleIdResult:
        with np.errstate(**err):  # ``identify`` looked up at call time (tests count the calls through the name)
            if filled is None:  # as before (a stand-in for identify need not know the argument)
                return identify(acc[:, 0], acc[:, 1], fs, nominal, noise_sigma=noise_sigma, antialias_hz=antialias_hz)
            return identify(acc[:, 0], acc[:, 1], fs, nominal, noise_sigma=noise_sigma, antialias_hz=antialias_hz,
                            filled=filled)
    return fn


def _claim(key: Hashable) -> tuple[Future[VehicleIdResult], bool]:
    """The memo's future for ``key`` and whether the caller must compute it (a new entry); under the lock."""
    global _jobs, _worker_pid
    if _worker_pid is not None and _worker_pid != os.getpid():  # a forked child: the parent's worker is not here
        _memo.clear()
        _jobs, _worker_pid = None, None
    fut = _memo.get(key)
    if fut is not None:
        _memo.move_to_end(key)
        return fut, False
    fut = Future()
    _memo[key] = fut
    while len(_memo) > MEMO_SIZE:
        _memo.popitem(last=False)  # an evicted run still in flight completes for whoever holds its future
    return fut, True


def _compute(key: Hashable, fut: Future[VehicleIdResult], fn: Callable[[], VehicleIdResult],
             reraise: bool = True) -> None:
    if not fut.set_running_or_notify_cancel():
        return
    try:
        fut.set_result(fn())
    except Exception as exc:  # deterministic: the same inputs fail the same way, so the failure is kept too
        fut.set_exception(exc)
    except BaseException as exc:  # an interrupt is not an outcome: forget it (a later caller computes again)
        with _lock:
            if _memo.get(key) is fut:
                del _memo[key]
        fut.set_exception(exc)
        if reraise:
            raise


def _work(jobs: queue.SimpleQueue[tuple[Hashable, Future[VehicleIdResult], Callable[[], VehicleIdResult]]]) -> None:
    while True:  # never dies: a job's failure is its future's
        key, fut, fn = jobs.get()
        _compute(key, fut, fn, reraise=False)


def memo_clear() -> None:
    """Forget every kept outcome (runs in flight complete for whoever holds them): as in a fresh process."""
    with _lock:
        _memo.clear()


def identify_memo(acc: np.ndarray, fs: float, nominal: VehicleParams, noise_sigma: float | None = None,
                  antialias_hz: float | None = None, filled: np.ndarray | None = None) -> VehicleIdResult:
    """``identify(acc[:, 0], acc[:, 1], fs, nominal, ...)`` through the process-wide memo: the same inputs give
    the same result object (or raise the same error) without identifying again; waits for a run the background
    worker has in hand. Thread-safe. ``filled``: identify's bit mask (None: not passed)."""
    key = _key(acc, fs, nominal, noise_sigma, antialias_hz, filled)
    with _lock:
        fut, mine = _claim(key)
    if mine:
        _compute(key, fut, _identify_fn(acc, fs, nominal, noise_sigma, antialias_hz, filled))
    return fut.result()


def _prefetch(acc: np.ndarray, fs: float, nominal: VehicleParams, noise_sigma: float | None,
              antialias_hz: float | None, filled: np.ndarray | None = None) -> None:
    """Start identifying on the background worker (nothing if the memo has it, done or in flight)."""
    global _jobs, _worker_pid
    key = _key(acc, fs, nominal, noise_sigma, antialias_hz, filled)
    with _lock:
        fut, mine = _claim(key)
        if not mine:
            return
        if _jobs is None:
            _jobs, _worker_pid = queue.SimpleQueue(), os.getpid()
            threading.Thread(target=_work, args=(_jobs,), name="roadstream-online-id", daemon=True).start()
        jobs = _jobs
    jobs.put((key, fut, _identify_fn(acc, fs, nominal, noise_sigma, antialias_hz, filled)))


# ------------------------------------------------------------------------------------------ the kernel

def _stretch(params: OnlineIdParams, buf: np.ndarray,
             fbuf: np.ndarray | None = None) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The window's usable stretch (None: too short) and, where ``fbuf`` (the window's filled bits) is given,
    the stretch's filled bits with the values interpolated here added (None where none is flagged)."""
    acc, lo, mine = _usable(buf, params.max_fill)
    if acc.shape[0] < MIN_DURATION_S * params.fs:
        return None, None
    if fbuf is None:
        return acc, None
    bits = np.asarray(fbuf[lo:lo + acc.shape[0]], np.int64) | (0 if mine is None else mine)
    return acc, bits if bits.any() else None


def _run(params: OnlineIdParams, buf: np.ndarray, nominal: VehicleParams,
         fbuf: np.ndarray | None = None) -> VehicleIdResult | None:
    acc, bits = _stretch(params, buf, fbuf)
    if acc is None:
        return None
    try:
        return identify_memo(acc, params.fs, nominal, params.noise_sigma, params.antialias_hz, bits)
    except _ID_ERRORS:
        # hostile or broken data (e.g. finite values near 1e300 overflow the FFT, the least squares
        # then fail to converge, or the fit is not a valid car): a skipped window, never a dead stage
        return None


def _submit(params: OnlineIdParams, buf: np.ndarray, nominal: VehicleParams, fbuf: np.ndarray | None = None) -> None:
    acc, bits = _stretch(params, buf, fbuf)
    if acc is not None:
        _prefetch(acc, params.fs, nominal, params.noise_sigma, params.antialias_hz, bits)


@dataclass
class _Tally:
    """The counters of one online_id_step call (a working copy of the state's)."""

    current: VehicleIdResult | None
    runs: int
    switches: int
    skipped: int
    history: tuple[tuple[int, bool], ...]

    def apply(self, params: OnlineIdParams, res: VehicleIdResult | None, n: int) -> bool:
        self.runs += 1
        accepted = False
        if res is None:
            self.skipped += 1
        elif res.ok and (self.current is None or significant_change(res, self.current, params)):
            self.current, accepted = res, True
            self.switches += 1
        self.history = (self.history + ((n, accepted),))[-20:]
        return accepted


def _filled_rows(state: OnlineIdState, filled: np.ndarray | None, size: int) -> tuple[np.ndarray | None,
                                                                                    np.ndarray | None]:
    """(the buffer's filled bits, the batch's), both None while no ``filled`` was ever given."""
    fbuf = getattr(state, "fbuf", None)  # a state from before the field: none
    if filled is None and fbuf is None:
        return None, None
    rows = np.zeros(size, np.int64) if filled is None else np.asarray(filled).ravel().astype(np.int64)
    if rows.size != size:
        raise ValueError(f"online identification: filled has {rows.size} rows, the batch {size}")
    m = state.buf.shape[0]
    old = np.zeros(m, np.int64) if fbuf is None or fbuf.size != m else np.asarray(fbuf, np.int64)
    return old, rows


def online_id_step(params: OnlineIdParams, state: OnlineIdState, acc_sprung: np.ndarray, acc_unsprung: np.ndarray,
                   nominal: VehicleParams, filled: np.ndarray | None = None
                   ) -> tuple[OnlineIdState, list[tuple[int, VehicleIdResult | None, bool]]]:
    """Feed one batch; identification runs where the counted samples reach ``next_at`` (and, with an
    ``apply_delay_s``, is applied ``n_delay`` samples later). ``filled``: the batch's filled bits (the
    resampler's column; module docstring), None: none flagged."""
    z = np.stack([np.asarray(acc_sprung, float), np.asarray(acc_unsprung, float)], axis=1)
    fbuf, frows = _filled_rows(state, filled, z.shape[0])
    buf, n, next_at = state.buf, state.n, state.next_at
    tally = _Tally(state.current, state.runs, state.switches, state.skipped, state.history)
    pending = list(state.pending)
    events: list[tuple[int, VehicleIdResult | None, bool]] = []
    w, delay = params.n_window, params.n_delay
    pos = 0
    while True:
        due = [t for t in (next_at, pending[0][0] if pending else -1) if t >= 0]
        stop = min(due) if due else -1
        take = z.shape[0] - pos if stop < 0 else min(z.shape[0] - pos, stop - n)
        if take > 0:
            buf = _append_tail(buf, z[pos:pos + take], w) if w > 0 else buf
            if fbuf is not None and frows is not None:
                fbuf = _append_tail(fbuf, frows[pos:pos + take], w) if w > 0 else fbuf
            n += take
            pos += take
        if stop < 0 or n < stop:
            break
        if pending and pending[0][0] == n:  # a run handed off n_delay samples ago: its result applies now
            job = pending.pop(0)
            res = _run(params, job[1], nominal, job[2] if len(job) > 2 else None)  # the memo has it (or waits for
            events.append((pos, res, tally.apply(params, res, n)))  # it), else computed here
            continue
        if delay > 0:
            window, fwin = buf.copy(), None if fbuf is None else fbuf.copy()
            _submit(params, window, nominal, fwin)
            pending.append((n + delay, window) if fwin is None else (n + delay, window, fwin))
        else:
            res = _run(params, buf, nominal, fbuf)
            events.append((pos, res, tally.apply(params, res, n)))
        next_at = n + params.n_every if params.n_every > 0 else -1
    return OnlineIdState(buf, n, next_at, tally.current, tally.runs, tally.switches, tally.skipped, tally.history,
                         tuple(pending), fbuf), events
