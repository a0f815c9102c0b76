"""Arbiter of the NARX-PASCKF hybrid (Qian et al. 2024, Sect. 4.2), and an uncertainty-weighted fusion.

Paper mode (``mode="paper"``), per sample, t measured from the arbiter's first sample:

    t < warmup_s (5 s)                                  -> NARX      (NARX_WARMUP)
    PASCKF estimate, sigma or eta not finite            -> NARX      (NARX_INVALID)
    t >= converge_timeout_s (10 s) and not converged    -> NARX      (NARX_UNCONVERGED)
    eta < eta_threshold (0.1)                           -> PASCKF    (PASCKF)
    otherwise (eta >= 0.1)                              -> NARX      (NARX_ETA)

    eta = |a_cal - a_sen| / |a_sen|   (Eq. 28, computed and guarded by the PASCKF kernel)

Between warmup_s and converge_timeout_s an unconverged PASCKF is still judged by eta alone:
the paper gives the filter 10 s to converge.

Fusion mode (``mode="fusion"``, ours), after the same warm-up, validity and convergence rules:

    w = sigma_n^2 / (sigma_n^2 + sigma_p^2)       (inverse-variance weight of the PASCKF)
    z = w z_p + (1 - w) z_n                       (FUSED; ``weight`` holds w)

sigma_p is the PASCKF's own posterior sigma of zr; sigma_n the NARX error sigma (per sample, or
the model file's validation residual, ``NarxModel.residual_std_m``). A caller may instead pass
``pasckf_weight`` per sample: the variance-minimising weight of two correlated estimates,
w = (s_n^2 - rho s_n s_p) / (s_n^2 + s_p^2 - 2 rho s_n s_p), calibrated per road class on the
in-band errors (the arbiter stage does, from roadstream/models/fusion_v2.json: :class:`FusionTable`). The filter's own
posterior sigma is full-band (it holds the unobservable long wavelengths) and far larger than
its in-band error, so inverse-variance weights from it leave the PASCKF out almost entirely. Both estimates must be of
the same quantity (the NARX's high-passed, delay-aligned road); the caller aligns them.

The fusion blend (the arbiter stage and fleet-ingest) weights the increments of d = pasckf - narx:
narx + F(w diff(d)) with F = HP / (1 - z^-1) (:func:`increment_blend`). While w holds this is
narx + w HP(d), the PASCKF's in-band content with the NARX's out-of-band level; a step of w (a class
change, the settle ramp's restart) weights only the increments that follow, so it adds no step
w HP(d) (mm of out-of-band difference) to the estimate. Blending the level w HP(d) did, and that
transient put the fused estimate below both of its inputs on P2's class C.

Every output sample carries ``source`` (an int code, names in SOURCE_NAMES) and ``weight``
(the share of the PASCKF in the output: 0 or 1 in paper mode). The only state is the first
sample's time, so chunked processing equals one pass.

>>> p = ArbiterParams()
>>> t = np.arange(0, 12_000_000_000, 1_000_000_000)
>>> s, out = arbiter_run(p, arbiter_init_state(), t, np.zeros(12), np.ones(12), np.full(12, 1e-3),
...                      np.full(12, 0.05), np.ones(12, bool))
>>> [SOURCE_NAMES[c] for c in out.source[[0, 6]]]
['narx_warmup', 'pasckf']
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.signal import butter

from roadstream.analysis.iso8608 import CLASS_LETTERS

__all__ = ["ArbiterParams", "ArbiterState", "ArbiterOutput", "FusionTable", "settle_ramp", "arbiter_init_state",
           "arbiter_run", "increment_blend_sos", "blend_increments", "increment_blend", "SOURCE_NAMES", "select_source",
           "arbiter_clock",
           "load_fusion_table",
           "NARX_WARMUP", "PASCKF", "NARX_ETA", "NARX_UNCONVERGED", "NARX_INVALID", "FUSED"]

NARX_WARMUP = 0
PASCKF = 1
NARX_ETA = 2
NARX_UNCONVERGED = 3
NARX_INVALID = 4
FUSED = 5
SOURCE_NAMES = ("narx_warmup", "pasckf", "narx_eta", "narx_unconverged", "narx_invalid", "fused")


@dataclass(frozen=True)
class ArbiterParams:
    mode: str = "paper"  # "paper" (Sect. 4.2) or "fusion"
    warmup_s: float = 5.0
    eta_threshold: float = 0.1
    converge_timeout_s: float = 10.0
    narx_sigma_m: float = math.nan  # fusion: NARX error sigma when no per-sample sigma is given

    def __post_init__(self) -> None:
        if self.mode not in ("paper", "fusion"):
            raise ValueError(f"arbiter: mode {self.mode!r} unknown; known: 'paper', 'fusion'")
        if not (self.warmup_s >= 0 and self.converge_timeout_s >= 0 and self.eta_threshold > 0):
            raise ValueError(f"arbiter: warmup_s, converge_timeout_s must be >= 0 and eta_threshold > 0, got {self!r}")


@dataclass(frozen=True)
class ArbiterState:
    t0_ns: int = -1  # time of the first sample seen; -1 before it
    started: bool = False


@dataclass(frozen=True)
class ArbiterOutput:
    estimate: np.ndarray  # m
    source: np.ndarray  # int8 codes, SOURCE_NAMES
    weight: np.ndarray  # share of the PASCKF in the estimate, 0..1

    def source_names(self) -> np.ndarray:
        return np.array(SOURCE_NAMES, dtype=object)[self.source]


def arbiter_init_state() -> ArbiterState:
    return ArbiterState()


def arbiter_run(params: ArbiterParams, state: ArbiterState, t_ns: np.ndarray, narx: np.ndarray,
                pasckf: np.ndarray, pasckf_sigma: np.ndarray, eta: np.ndarray, converged: np.ndarray,
                narx_sigma: np.ndarray | None = None,
                pasckf_weight: np.ndarray | None = None) -> tuple[ArbiterState, ArbiterOutput]:
    """Choose (or blend) the NARX and PASCKF estimates per sample; see the module docstring."""
    t = np.asarray(t_ns)
    if t.ndim != 1 or not (t.size == 0 or np.issubdtype(t.dtype, np.integer)):
        raise ValueError(f"arbiter: t_ns must be 1-D integer nanoseconds, got dtype {t.dtype}, shape {t.shape}")
    t = t.astype(np.int64)
    arrays = {"narx": narx, "pasckf": pasckf, "pasckf_sigma": pasckf_sigma, "eta": eta}
    if narx_sigma is not None:
        arrays["narx_sigma"] = narx_sigma
    cols = {k: np.asarray(v, float) for k, v in arrays.items()}
    conv = np.asarray(converged, bool)
    for k, v in [*cols.items(), ("converged", conv)]:
        if v.shape != t.shape:
            raise ValueError(f"arbiter: {k} has shape {v.shape}, t_ns has {t.shape}")
    if t.size == 0:
        return state, ArbiterOutput(np.empty(0), np.empty(0, np.int8), np.empty(0))
    st = state if state.started else ArbiterState(int(t[0]), True)
    _, warm2, late2 = arbiter_clock(t[:, None], np.array([st.t0_ns]), np.array([t.size]), params.warmup_s,
                                    params.converge_timeout_s)
    warm, late = warm2[:, 0], late2[:, 0]
    zn, zp, sp, e = cols["narx"], cols["pasckf"], cols["pasckf_sigma"], cols["eta"]
    valid = np.isfinite(zp) & np.isfinite(e) & (np.isfinite(sp) if params.mode == "fusion" else True)

    unconv = late & ~conv
    share: np.ndarray | None = None
    if params.mode == "fusion" and pasckf_weight is not None:
        # calibrated weight per sample (e.g. per road class, from the estimators' in-band error
        # variances and their correlation: tools/calibrate_fusion.py)
        share = np.asarray(pasckf_weight, float)
        if share.shape != t.shape:
            raise ValueError(f"arbiter: pasckf_weight has shape {share.shape}, t_ns has {t.shape}")
    elif params.mode == "fusion":
        sn = cols["narx_sigma"] if narx_sigma is not None else np.full(t.size, params.narx_sigma_m)
        if not np.all(np.isfinite(sn[~warm & valid & ~unconv])):
            raise ValueError("arbiter: fusion mode needs a finite NARX sigma (narx_sigma or params.narx_sigma_m)")
        vn, vp = sn * sn, sp * sp
        with np.errstate(invalid="ignore", divide="ignore"):
            share = np.where(vn + vp > 0, vn / (vn + vp), 0.5)
    source, weight = select_source(params.mode, warm, late, conv, valid, e, params.eta_threshold, share)
    zp_safe = np.where(np.isfinite(zp), zp, 0.0)
    est = np.where(weight >= 1.0, zp_safe, np.where(weight <= 0.0, zn, weight * zp_safe + (1.0 - weight) * zn))
    return st, ArbiterOutput(est, source, weight)


def arbiter_clock(t_ns: np.ndarray, t0_ns: np.ndarray, counts: np.ndarray, warmup_s: float,
                  converge_timeout_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(new t0 (A,), warm (N, A), late (N, A)) for rows t_ns (N, A): t0 = each lane's first sample
    (-1: none yet), warm = t - t0 < warmup_s, late = t - t0 >= converge_timeout_s, in integer ns."""
    t0 = np.where((t0_ns < 0) & (counts > 0), t_ns[0] if t_ns.shape[0] else t0_ns, t0_ns)
    el = t_ns - t0[None, :]
    return t0, el < int(round(warmup_s * 1e9)), el >= int(round(converge_timeout_s * 1e9))


def select_source(mode: str, warm: np.ndarray, late: np.ndarray, converged: np.ndarray, valid: np.ndarray,
                  eta: np.ndarray, eta_threshold: float, share: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(source codes int8, PASCKF share): the mode's rule, then the precedence (any shape, elementwise).

    paper: PASCKF where eta < eta_threshold, else NARX_ETA (share 0/1); fusion: FUSED with ``share``
    (NaN -> 0, clipped to 0..1). Then NARX_UNCONVERGED where late and not converged, NARX_INVALID
    where not valid, NARX_WARMUP where warm, each with share 0 (the later rule wins).
    """
    if mode == "paper":
        use_p = eta < eta_threshold
        source = np.where(use_p, PASCKF, NARX_ETA).astype(np.int8)
        weight = use_p.astype(float)
    else:
        source = np.full(np.shape(warm), FUSED, np.int8)
        weight = np.clip(np.nan_to_num(np.asarray(share, float), nan=0.0), 0.0, 1.0)
    for mask, code in ((late & ~converged, NARX_UNCONVERGED), (~valid, NARX_INVALID), (warm, NARX_WARMUP)):
        source[mask] = code
        weight[mask] = 0.0
    return source, weight


def load_fusion_table(path: Any = None) -> FusionTable:
    """The fusion table of ``path`` (None: the packaged roadstream/models/fusion_v2.json)."""
    import json
    from pathlib import Path

    if path is None:
        from importlib import resources

        text = (resources.files("roadstream") / "models" / "fusion_v2.json").read_text()
    else:
        text = Path(path).read_text()
    return FusionTable.from_json(json.loads(text), path or "roadstream/models/fusion_v2.json")


@dataclass(frozen=True)
class FusionTable:
    """The fusion mode's calibrated weights: per class (A-H), sensor noise and speed (tools/calibrate_fusion.py).

    ``w[class, noise, speed]`` is the PASCKF's variance-minimising share, ``s[...]`` the blend's
    in-band error sigma (m). :meth:`lookup` interpolates linearly in speed (clamped to the
    calibrated range) and takes the noise row nearest in log to the PASCKF's sensor noise (the
    largest, the conservative row, where it is not known). A ``roadstream.fusion/1`` file (one
    weight per class) reads as a table with one noise and one speed.
    """

    noise: np.ndarray  # (K,) m/s^2
    speeds: np.ndarray  # (S,) m/s
    w: np.ndarray  # (8, K, S)
    s: np.ndarray  # (8, K, S)

    @classmethod
    def from_json(cls, doc: Mapping[str, Any], where: Any) -> FusionTable:
        fmt = doc.get("format")
        classes = doc.get("classes") or {}
        if "E" not in classes:
            raise ValueError(f"arbiter: fusion model {where}: no class E entry (classes F-H use E's)")
        def grid(c: str, key: str) -> np.ndarray:
            v = np.asarray(classes.get(c, classes["E"])[key], float)
            return v.reshape(1, 1) if fmt == "roadstream.fusion/1" else v
        if fmt == "roadstream.fusion/1":
            noise, speeds = np.array([np.nan]), np.array([10.0])
        elif fmt == "roadstream.fusion/2":
            noise = np.asarray(doc["noise_m_s2"], float)
            speeds = np.asarray(doc["speeds_kmh"], float) / 3.6
        else:
            raise ValueError(f"arbiter: fusion model {where}: format {fmt!r}; known: roadstream.fusion/1, /2")
        w = np.stack([grid(c, "w_pasckf") for c in CLASS_LETTERS])
        s = np.stack([grid(c, "sigma_fused_m") for c in CLASS_LETTERS])
        if w.shape != (8, noise.size, speeds.size) or s.shape != w.shape:
            raise ValueError(f"arbiter: fusion model {where}: weights of shape {w.shape}, expected "
                             f"(8, {noise.size}, {speeds.size})")
        return cls(noise, speeds, w, s)

    def lookup(self, ci: np.ndarray, speed: np.ndarray, noise: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(weight, sigma) per sample for class index ci, speed (m/s) and sensor noise (m/s^2)."""
        n = ci.size
        noise = np.asarray(noise, float)
        v = np.asarray(speed, float)
        v = np.where(np.isfinite(v), v, self.speeds[len(self.speeds) // 2])
        one_noise = bool(n) and bool((noise == noise[0]).all() or np.isnan(noise).all())
        if one_noise and (ci == ci[0]).all():
            # one class and one sensor noise (a live tick, most of a replay's batches): one row of the table
            c, kk = int(ci[0]), self._noise_row(float(noise[0]))
            return np.interp(v, self.speeds, self.w[c, kk]), np.interp(v, self.speeds, self.s[c, kk])
        if one_noise or self.noise.size <= 1:
            k = np.full(n, self._noise_row(float(noise[0])) if n else 0, int)
        else:
            with np.errstate(divide="ignore", invalid="ignore"):
                d = np.abs(np.log(noise)[:, None] - np.log(self.noise)[None, :])
            k = np.where(np.isfinite(noise) & (noise > 0), np.argmin(np.nan_to_num(d, nan=np.inf), axis=1),
                         self.noise.size - 1)
        w, s = np.empty(n), np.empty(n)
        for c in np.unique(ci):
            for kk in np.unique(k[ci == c]):
                m = (ci == c) & (k == kk)
                w[m] = np.interp(v[m], self.speeds, self.w[c, kk])
                s[m] = np.interp(v[m], self.speeds, self.s[c, kk])
        return w, s

    def _noise_row(self, noise: float) -> int:
        """The table's noise row nearest in log to ``noise``; the largest (conservative) one when unknown."""
        if self.noise.size <= 1:
            return 0
        if not (math.isfinite(noise) and noise > 0):
            return self.noise.size - 1
        return int(np.argmin(np.abs(math.log(noise) - np.log(self.noise))))


def increment_blend_sos(blend_hz: float, fs: float = 100.0) -> np.ndarray:
    """The fusion's blend filter F = HP(z) / (1 - z^-1), one stable 2nd-order section.

    HP is the 2nd-order Butterworth high-pass at blend_hz; its double zero at z = 1 cancels the
    integrator's pole. The blend is narx + F(w diff(d)), d = pasckf - narx: with w held it equals
    narx + w HP(d); when w changes, only the increments of d that follow are weighted differently.
    """
    hp = butter(2, blend_hz, btype="highpass", fs=fs, output="sos")[0]
    return np.array([[hp[0], -hp[0], 0.0, 1.0, hp[4], hp[5]]])


def blend_increments(d: np.ndarray, d_prev: np.ndarray | float, counts: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray | float]:
    """(the increments of d, the new d_prev): d (N,) or (N, lanes) NaN where the difference is not valid.

    An increment counts only where d and the sample before it (d_prev for the first row) are
    finite, so a gap restarts the blend at the new level instead of adding the jump. With lanes,
    lane l has ``counts[l]`` rows and its d_prev is the last of them. Chunked calls equal one pass.
    """
    d = np.asarray(d, float)
    if d.ndim == 1:
        prev = np.concatenate([[d_prev], d[:-1]]) if d.size else d
        new_prev: np.ndarray | float = float(d[-1]) if d.size else float(d_prev)
    else:
        dp = np.asarray(d_prev, float)
        prev = np.vstack([dp[None, :], d[:-1]]) if d.shape[0] else d
        c = np.asarray(counts, np.int64)
        last = d[np.maximum(c - 1, 0), np.arange(d.shape[1])] if d.shape[0] else dp
        new_prev = np.where(c > 0, last, dp)
    return np.where(np.isfinite(d) & np.isfinite(prev), d - prev, 0.0), new_prev


def increment_blend(sos: np.ndarray, w: np.ndarray, d: np.ndarray, d_prev: float,
                    zi: np.ndarray | None) -> tuple[np.ndarray, float, np.ndarray]:
    """y = F(w diff(d)) for one vehicle (F: increment_blend_sos); returns (y, the new d_prev, the new zi)."""
    from .sos import sosfilt_fast

    dd, new_prev = blend_increments(d, d_prev)
    y, zf = sosfilt_fast(sos, np.asarray(w, float) * dd, np.zeros((sos.shape[0], 2)) if zi is None else zi)
    return y, float(new_prev), zf


def settle_ramp(t_ns: np.ndarray, ci: np.ndarray, counts: np.ndarray, last_class: np.ndarray, since_ns: np.ndarray,
                warm_end_ns: np.ndarray, settle_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fusion's PASCKF-share ramp: 0 -> 1 over ``settle_s`` after each NARX class change and after the warm-up.

    Rows (N) by lanes (A, vehicles): ``t_ns``, ``ci`` (class index) are (N, A), lane a using its first
    ``counts[a]`` rows; ``last_class``, ``since_ns`` (A,) are the class of each lane's previous row and
    since when it holds; ``warm_end_ns`` (A,) when each lane's warm-up ends. Returns (ramp (N, A), the new
    last_class, the new since_ns); a lane without rows keeps its state. Chunked calls equal one pass.

    >>> t = np.arange(4, dtype=np.int64)[:, None] * 1_000_000_000
    >>> r, c, s = settle_ramp(t, np.array([[2], [2], [3], [3]]), np.array([4]), np.array([2]), np.array([0]),
    ...                       np.array([0]), 2.0)
    >>> r[:, 0].tolist(), c.tolist(), s.tolist()
    ([0.0, 0.5, 0.0, 0.5], [3], [2000000000])
    """
    n, a = ci.shape
    prev = np.vstack([last_class[None, :], ci[:-1]])
    idx = np.where(ci != prev, np.arange(n)[:, None], -1)
    np.maximum.accumulate(idx, axis=0, out=idx)
    since = np.where(idx >= 0, np.take_along_axis(t_ns, np.maximum(idx, 0), axis=0), since_ns[None, :])
    has = counts > 0
    last = np.maximum(counts - 1, 0)
    lanes = np.arange(a)
    new_class = np.where(has, ci[last, lanes], last_class)
    new_since = np.where(has, since[last, lanes], since_ns)
    if settle_s <= 0:
        return np.ones((n, a)), new_class, new_since
    since = np.maximum(since, warm_end_ns[None, :])
    return np.clip((t_ns - since) * 1e-9 / settle_s, 0.0, 1.0), new_class, new_since
