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
from dataclasses import dataclass, replace
from typing import Any, Mapping

import numpy as np
from scipy.signal import butter, sosfilt_zi

from .arbiter import (
    FUSED,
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
    rows = np.arange(N)[:, None] < cnt[None, :]
    zp_raw, zn = cols["pasckf_elevation"], cols["narx_elevation"]
    okp = np.isfinite(zp_raw) & rows
    sp, eta = cols["pasckf_sigma"], cols["eta"]
    cls = cols["narx_class"]
    ci = np.clip(np.where(np.isfinite(cls), cls, 2.0), 0, 7).astype(int)
    t0, warm, late = arbiter_clock(t, state.t0_ns, cnt, setup.warmup_s, setup.converge_timeout_s)
    zn0 = np.where(np.isfinite(zn), zn, 0.0)
    new = replace(state, t0_ns=t0)
    s_fused = share = None
    if setup.fusion is None:
        zp, hp_zi, hp_started, hp_last = paper_highpass(setup.sos_hp, state.hp_zi, state.hp_started, zp_raw, okp,
                                                        cnt, state.hp_last)
        new = replace(new, hp_zi=hp_zi, hp_started=hp_started, hp_last=hp_last)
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
        new = replace(new, last_class=last_class, since_ns=since)
    code8, weight = select_source(setup.mode, warm, late, np.asarray(cols["converged"]) > 0.5, valid, eta,
                                  setup.eta_threshold, share)
    if setup.fusion is None:
        est = np.where(weight >= 1.0, np.where(np.isfinite(zp), zp, 0.0), zn0)
    else:  # the share weights the increments of d = pasckf - narx: a change of share moves nothing at once
        d = np.where(np.isfinite(zp) & ~warm, zp - zn0, np.nan)
        y, d_prev, blend_zi = fusion_blend(setup.sos_blend, np.where(code8 == FUSED, weight, 0.0), d,
                                           state.d_prev, state.blend_zi, cnt)
        new = replace(new, d_prev=d_prev, blend_zi=blend_zi)
        est = zn0 + y
    code = code8.astype(int)
    est, source = contract_source(code, est, zn, weight)
    sigma = output_sigma(code, sp, cols["narx_sigma"], s_fused)
    return new, {"elevation": est, "sigma": sigma, "source": source, "source_reason": code.astype(float),
                 "weight": weight, "road_class": cls}
