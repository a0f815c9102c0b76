"""The arbiter's rules (Qian et al. 2024, Sect. 4.2, and our fusion), lane-first: one step function for the
arbiter stage (one lane) and fleet-ingest (one lane per vehicle).

Row tables are (N, A): N rows, A lanes, lane a using its first ``counts[a]`` rows (the rest is
padding and comes out as padding). State has the lane axis first (:class:`ArbiterLanes`). Every
function is pure: the state passed in is never modified, the new one is returned. The equations
(roadstream/kernels/arbiter.py has the 1-D ``arbiter_run`` and the fusion table):

* clock (:func:`~roadstream.kernels.arbiter.arbiter_clock`): t0 = a lane's first sample;
  warm = t - t0 < warmup_s, late = t - t0 >= converge_timeout_s (integer ns).
* source and share (:func:`~roadstream.kernels.arbiter.select_source`), precedence warm-up > invalid >
  unconverged-after-timeout > the mode's rule: paper: PASCKF when eta < eta_threshold, else NARX
  (share 0/1); fusion: FUSED with share w (the table weight times the settle ramp, clipped to 0..1).
* validity: the PASCKF estimate and eta finite (fusion: its sigma too, and the NARX estimate).
* paper high-pass (:func:`paper_highpass`): the PASCKF estimate through the 2nd-order high-pass at
  highpass_hz, started in the steady state of the lane's first valid value, invalid samples held
  at the last valid one (before any in this call: the call's first valid one) and output NaN.
* fusion blend (:func:`fusion_blend`): narx + F(w diff(pasckf - narx)), F = HP/(1 - z^-1)
  (:func:`roadstream.kernels.arbiter.increment_blend_sos`).
* sigma (:func:`output_sigma`): the PASCKF's sigma where it is the source, the table's blend sigma
  where fused, else the NARX's.
* contract (:func:`contract_source`): arbiter codes to /estimate/road sources (0 narx, 1 pasckf,
  2 fused); 3 (none) and a NaN estimate where the NARX estimate is missing and not fully replaced.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np
from scipy.signal import butter, sosfilt_zi

from .arbiter import (
    FUSED,
    NARX_INVALID,
    NARX_UNCONVERGED,
    NARX_WARMUP,
    PASCKF,
    FusionTable,
    arbiter_clock,
    blend_increments,
    increment_blend_sos,
    select_source,
    settle_ramp,
)
from .sos_batched import sos_run_lanes

__all__ = ["ArbiterSetup", "ArbiterLanes", "arbiter_setup", "arbiter_lanes_init", "arbiter_lanes_take",
           "arbiter_clock", "select_source", "paper_highpass", "fusion_blend", "output_sigma",
           "contract_source",
           "arbiter_step", "CONTRACT", "ARBITER_OUT"]

# arbiter code -> contract source (roadstream.io.contract.SOURCE_NAMES: 0 narx, 1 pasckf, 2 fused, 3 none)
CONTRACT = np.array([0, 1, 0, 0, 0, 2], dtype=float)
ARBITER_OUT = ("elevation", "sigma", "source", "source_reason", "weight", "road_class")


@dataclass(frozen=True)
class ArbiterSetup:
    """What the step needs besides state: the mode's thresholds, its filters and (fusion) the table."""

    mode: str
    warmup_s: float
    eta_threshold: float
    converge_timeout_s: float
    settle_s: float
    sos_hp: np.ndarray  # paper: the PASCKF estimate's high-pass
    sos_blend: np.ndarray  # fusion: F
    fusion: FusionTable | None
    noise_rows: dict[float | None, int] = field(default_factory=dict, compare=False, repr=False)  # a memo of
    # the fusion table's noise row per sensor noise (the one-lane fast path's)


def arbiter_setup(p: Any, fusion: FusionTable | None = None) -> ArbiterSetup:
    """The setup of the arbiter stage's params ``p`` (mode, warmup_s, eta_threshold, converge_timeout_s,
    highpass_hz, settle_s, blend_hz); fusion mode needs the table (``load_fusion_table``)."""
    if p.mode not in ("paper", "fusion"):
        raise ValueError(f"arbiter: mode {p.mode!r} unknown; known: 'paper', 'fusion'")
    if p.mode == "fusion" and fusion is None:
        raise ValueError("arbiter: fusion mode needs its fusion table")
    return ArbiterSetup(p.mode, float(p.warmup_s), float(p.eta_threshold), float(p.converge_timeout_s),
                        float(p.settle_s), butter(2, p.highpass_hz, btype="highpass", fs=100.0, output="sos"),
                        increment_blend_sos(p.blend_hz), fusion if p.mode == "fusion" else None)


@dataclass(frozen=True)
class ArbiterLanes:
    """The arbiter's state per lane (both modes: a swap may change the mode and keep the state)."""

    t0_ns: np.ndarray  # (A,) int64: first sample's time, -1 before it
    hp_zi: np.ndarray  # (A, 1, 2): paper high-pass state
    hp_started: np.ndarray  # (A,) bool: the high-pass has seen a valid sample
    hp_last: np.ndarray  # (A,): the last valid PASCKF value (NaN: none yet), held through missing ones
    blend_zi: np.ndarray  # (A, 1, 2): fusion blend filter state
    d_prev: np.ndarray  # (A,): the last row's pasckf - narx (NaN: not valid)
    last_class: np.ndarray  # (A,) int64: NARX class of the last row (-1: none yet)
    since_ns: np.ndarray  # (A,) int64: ... and since when


def arbiter_lanes_init(lanes: int) -> ArbiterLanes:
    return ArbiterLanes(np.full(lanes, -1, np.int64), np.zeros((lanes, 1, 2)), np.zeros(lanes, bool),
                        np.full(lanes, math.nan), np.zeros((lanes, 1, 2)), np.full(lanes, math.nan),
                        np.full(lanes, -1, np.int64),
                        np.zeros(lanes, np.int64))


def arbiter_lanes_take(state: ArbiterLanes, idx: np.ndarray) -> ArbiterLanes:
    """The lanes ``idx`` of ``state`` (copies)."""
    return ArbiterLanes(*(getattr(state, f)[idx] for f in ArbiterLanes.__dataclass_fields__))


def paper_highpass(sos: np.ndarray, zi: np.ndarray, started: np.ndarray, zp_raw: np.ndarray, ok: np.ndarray,
                   counts: np.ndarray, last: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(high-passed PASCKF estimate (N, A), NaN where not ``ok``; new zi; new started; new last); see the
    module doc. ``last`` (A,): the last valid value of each lane before this batch (NaN: none yet), held
    through missing values across batch boundaries too, so a split inside a run of them changes nothing."""
    N, A = zp_raw.shape
    prev = np.full(A, np.nan) if last is None else np.asarray(last, float)
    has = ok.any(axis=0)
    first = np.argmax(ok, axis=0)
    v_first = zp_raw[first, np.arange(A)]
    zi = np.array(zi, float)
    start = has & ~started
    zi[start] = sosfilt_zi(sos)[None] * v_first[start][:, None, None]
    started = started | has
    idx = np.where(ok, np.arange(N)[:, None], 0)
    np.maximum.accumulate(idx, axis=0, out=idx)
    held = np.where(ok, zp_raw, np.nan)
    held = np.where(ok, zp_raw, np.take_along_axis(held, idx, axis=0))  # the last valid value through NaNs
    before = np.where(np.isfinite(prev), prev, np.where(has, v_first, 0.0))  # rows before the batch's first
    held = np.where(np.isfinite(held), held, before[None, :])
    zp = sos_run_lanes(sos, zi, held, np.where(started, counts, 0))
    rows = np.arange(N)[:, None] < np.asarray(counts)[None, :]
    lastrow = np.where(ok & rows, np.arange(N)[:, None], -1).max(axis=0)
    new_last = np.where(lastrow >= 0, zp_raw[np.maximum(lastrow, 0), np.arange(A)], prev)
    return np.where(ok, zp, np.nan), zi, started, new_last


def fusion_blend(sos: np.ndarray, share: np.ndarray, d: np.ndarray, d_prev: np.ndarray, zi: np.ndarray,
                 counts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(F(share diff(d)) (N, A), new d_prev, new zi): d = pasckf - narx, NaN where not valid."""
    inc, new_prev = blend_increments(d, d_prev, counts)
    z = np.array(zi, float)
    y = sos_run_lanes(sos, z, np.ascontiguousarray(share * inc), counts)
    return y, np.asarray(new_prev, float), z


def output_sigma(code: np.ndarray, pasckf_sigma: np.ndarray, narx_sigma: np.ndarray,
                 fused_sigma: np.ndarray | None) -> np.ndarray:
    """The estimate's sigma: the PASCKF's where it is the source, the blend's where fused, else the NARX's."""
    sigma = np.where(code == PASCKF, pasckf_sigma, narx_sigma)
    return sigma if fused_sigma is None else np.where(code == FUSED, fused_sigma, sigma)


def contract_source(code: np.ndarray, estimate: np.ndarray, narx_raw: np.ndarray,
                    weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(estimate, contract source): 3 and NaN where the NARX estimate is missing and the share is below 1."""
    none = ~np.isfinite(narx_raw) & (weight < 1.0)
    return np.where(none, np.nan, estimate), np.where(none, 3.0, CONTRACT[code])


def arbiter_step(setup: ArbiterSetup, state: ArbiterLanes, cols: Mapping[str, np.ndarray],
                 counts: np.ndarray) -> tuple[ArbiterLanes, dict[str, np.ndarray]]:
    """The arbiter over (N, A) tables: t_ns, narx_elevation, narx_sigma, narx_class, pasckf_elevation,
    pasckf_sigma, eta, converged and (fusion) speed, pasckf_sigma_acc. Returns (new state, ARBITER_OUT)."""
    cnt = np.asarray(counts, np.int64)
    t = np.asarray(cols["t_ns"], np.int64)
    N, A = t.shape
    if N == 0:
        return state, {k: np.zeros((0, A)) for k in ARBITER_OUT}
    if A == 1 and N <= SMALL_ROWS and setup.fusion is not None and int(cnt[0]) == N:
        return _fusion_one_lane(setup, state, cols, t[:, 0])
    rows = np.arange(N)[:, None] < cnt[None, :]
    zp_raw, zn = cols["pasckf_elevation"], cols["narx_elevation"]
    okp = np.isfinite(zp_raw) & rows
    sp, eta = cols["pasckf_sigma"], cols["eta"]
    cls = cols["narx_class"]
    ci = np.clip(np.where(np.isfinite(cls), cls, 2.0), 0, 7).astype(int)
    t0, warm, late = arbiter_clock(t, state.t0_ns, cnt, setup.warmup_s, setup.converge_timeout_s)
    zn0 = np.where(np.isfinite(zn), zn, 0.0)
    new = _lanes(state, t0_ns=t0)
    s_fused = share = None
    if setup.fusion is None:
        zp, hp_zi, hp_started, hp_last = paper_highpass(setup.sos_hp, state.hp_zi, state.hp_started, zp_raw, okp,
                                                        cnt, state.hp_last)
        new = _lanes(new, hp_zi=hp_zi, hp_started=hp_started, hp_last=hp_last)
        valid = np.isfinite(zp) & np.isfinite(eta)
    else:
        zp = np.where(okp & np.isfinite(zn), zp_raw, np.nan)
        valid = np.isfinite(zp) & np.isfinite(eta) & np.isfinite(sp)
        w_tab, s_fused = setup.fusion.lookup(ci.ravel(), np.asarray(cols["speed"], float).ravel(),
                                             np.asarray(cols["pasckf_sigma_acc"], float).ravel())
        w_tab, s_fused = w_tab.reshape(ci.shape), s_fused.reshape(ci.shape)
        ramp, last_class, since = settle_ramp(t, ci, cnt, state.last_class, state.since_ns,
                                              t0 + int(round(setup.warmup_s * 1e9)), setup.settle_s)
        share = w_tab * ramp
        new = _lanes(new, last_class=last_class, since_ns=since)
    code8, weight = select_source(setup.mode, warm, late, np.asarray(cols["converged"]) > 0.5, valid, eta,
                                  setup.eta_threshold, share)
    if setup.fusion is None:
        est = np.where(weight >= 1.0, np.where(np.isfinite(zp), zp, 0.0), zn0)
    else:  # the share weights the increments of d = pasckf - narx: a change of share moves nothing at once
        d = np.where(np.isfinite(zp) & ~warm, zp - zn0, np.nan)
        y, d_prev, blend_zi = fusion_blend(setup.sos_blend, np.where(code8 == FUSED, weight, 0.0), d,
                                           state.d_prev, state.blend_zi, cnt)
        new = _lanes(new, d_prev=d_prev, blend_zi=blend_zi)
        est = zn0 + y
    code = code8.astype(int)
    est, source = contract_source(code, est, zn, weight)
    sigma = output_sigma(code, sp, cols["narx_sigma"], s_fused)
    return new, {"elevation": est, "sigma": sigma, "source": source, "source_reason": code.astype(float),
                 "weight": weight, "road_class": cls}


SMALL_ROWS = 8  # one lane with at most this many rows (a live tick's 1-2): the fusion step row by row in floats


def _lanes(state: ArbiterLanes, **changes: Any) -> ArbiterLanes:
    """``dataclasses.replace(state, **changes)`` by the constructor (a third of the cost)."""
    return ArbiterLanes(changes.get("t0_ns", state.t0_ns), changes.get("hp_zi", state.hp_zi),
                        changes.get("hp_started", state.hp_started), changes.get("hp_last", state.hp_last),
                        changes.get("blend_zi", state.blend_zi), changes.get("d_prev", state.d_prev),
                        changes.get("last_class", state.last_class), changes.get("since_ns", state.since_ns))


def _clip(x: float, lo: float, hi: float) -> float:
    """``np.clip`` of one float (NaN stays NaN, a value equal to a bound is kept, -0.0 included)."""
    return lo if x < lo else (hi if x > hi else x)


def _fusion_one_lane(setup: ArbiterSetup, state: ArbiterLanes, cols: Mapping[str, np.ndarray],
                     t: np.ndarray) -> tuple[ArbiterLanes, dict[str, np.ndarray]]:
    """:func:`arbiter_step` in fusion mode for one lane of a few rows, all of them used: the same operations
    in the same order, on Python floats instead of (N, 1) arrays (the per-call cost of numpy on a live tick's
    1-2 rows is most of the step's). tests/stages/test_small_batch_arbiter.py holds it to the general path
    bit for bit."""
    fus = setup.fusion
    assert fus is not None
    isfinite = math.isfinite
    n = t.shape[0]
    tl = t.tolist()
    zp_raw = cols["pasckf_elevation"][:, 0].tolist()
    zn = cols["narx_elevation"][:, 0].tolist()
    sp = cols["pasckf_sigma"][:, 0].tolist()
    eta = cols["eta"][:, 0].tolist()
    conv = cols["converged"][:, 0].tolist()
    cls_col = cols["narx_class"]
    cls = cls_col[:, 0].tolist()
    t0 = int(state.t0_ns[0])
    if t0 < 0:
        t0 = tl[0]
    warm_ns, late_ns = int(round(setup.warmup_s * 1e9)), int(round(setup.converge_timeout_s * 1e9))
    ci = [int(_clip(c if isfinite(c) else 2.0, 0.0, 7.0)) for c in cls]
    noise = cols["pasckf_sigma_acc"][:, 0].tolist()
    speed = np.asarray(cols["speed"], float).ravel()
    nz0 = noise[0]
    if all(c == ci[0] for c in ci) and (all(x == nz0 for x in noise) or all(math.isnan(x) for x in noise)):
        # FusionTable.lookup's one-class, one-noise case, with the noise row memoised on the setup
        key = nz0 if isfinite(nz0) else None
        kk = setup.noise_rows.get(key)
        if kk is None:
            kk = setup.noise_rows[key] = fus._noise_row(float(nz0))
        v = speed if all(isfinite(x) for x in speed.tolist()) else np.where(
            np.isfinite(speed), speed, fus.speeds[len(fus.speeds) // 2])
        w_l = np.interp(v, fus.speeds, fus.w[ci[0], kk]).tolist()
        s_l = np.interp(v, fus.speeds, fus.s[ci[0], kk]).tolist()
    else:
        w_tab, s_fused = fus.lookup(np.array(ci), speed, np.asarray(cols["pasckf_sigma_acc"], float).ravel())
        w_l, s_l = w_tab.tolist(), s_fused.tolist()
    # the settle ramp (arbiter.settle_ramp), the blend's increments and filter (fusion_blend), row by row
    last_class, since = int(state.last_class[0]), int(state.since_ns[0])
    warm_end = t0 + warm_ns
    d_prev = float(state.d_prev[0])
    sos = setup.sos_blend
    if sos.shape[0] != 1:
        raise ValueError("arbiter: the blend filter must be one section")
    b0, b1, b2, _a0, a1, a2 = sos[0].tolist()
    z0, z1 = state.blend_zi[0, 0].tolist()
    est, sigma, source, reason, weight = ([0.0] * n for _ in range(5))
    for i in range(n):
        ti = tl[i]
        el = ti - t0
        warm, late = el < warm_ns, el >= late_ns
        c = ci[i]
        if c != last_class:
            since = ti
        last_class = c
        if setup.settle_s <= 0:
            ramp = 1.0
        else:
            ramp = _clip((ti - max(since, warm_end)) * 1e-9 / setup.settle_s, 0.0, 1.0)
        zni = zn[i]
        zn_ok = isfinite(zni)
        zn0 = zni if zn_ok else 0.0
        zpi = zp_raw[i] if isfinite(zp_raw[i]) and zn_ok else math.nan
        zp_ok = isfinite(zpi)
        valid = zp_ok and isfinite(eta[i]) and isfinite(sp[i])
        share = w_l[i] * ramp
        code, wgt = FUSED, _clip(0.0 if math.isnan(share) else share, 0.0, 1.0)
        if late and not conv[i] > 0.5:
            code, wgt = NARX_UNCONVERGED, 0.0
        if not valid:
            code, wgt = NARX_INVALID, 0.0
        if warm:
            code, wgt = NARX_WARMUP, 0.0
        d = zpi - zn0 if zp_ok and not warm else math.nan
        inc = d - d_prev if isfinite(d) and isfinite(d_prev) else 0.0
        d_prev = d
        xn = (wgt if code == FUSED else 0.0) * inc
        cur = b0 * xn + z0
        z0 = b1 * xn - a1 * cur + z1
        z1 = b2 * xn - a2 * cur
        e = zn0 + cur
        if not zn_ok and wgt < 1.0:
            est[i], source[i] = math.nan, 3.0
        else:
            est[i], source[i] = e, float(CONTRACT[code])
        sg = sp[i] if code == PASCKF else cols["narx_sigma"][i, 0]
        sigma[i] = s_l[i] if code == FUSED else float(sg)
        reason[i], weight[i] = float(code), wgt
    new = ArbiterLanes(np.array([t0], np.int64), state.hp_zi, state.hp_started, state.hp_last,
                       np.array([[[z0, z1]]]), np.array([d_prev]), np.array([last_class], np.int64),
                       np.array([since], np.int64))
    col = np.array
    return new, {"elevation": col(est)[:, None], "sigma": col(sigma)[:, None], "source": col(source)[:, None],
                 "source_reason": col(reason)[:, None], "weight": col(weight)[:, None], "road_class": cls_col}
