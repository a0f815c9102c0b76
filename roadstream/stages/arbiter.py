"""Arbiter stage: which estimate to trust, per sample (Qian et al. 2024, Sect. 4.2), or a fusion of both."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from scipy.signal import butter, sosfilt_zi

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage
from roadstream.kernels.sos import sosfilt_fast
from roadstream.kernels.arbiter import (
    FUSED, NARX_WARMUP, PASCKF, ArbiterParams, ArbiterState, FusionTable, arbiter_init_state, arbiter_run,
    increment_blend, increment_blend_sos, settle_ramp,
)

# contract source codes (roadstream.io.contract.SOURCE_NAMES): 0 narx, 1 pasckf, 2 fused, 3 none
_CONTRACT = np.array([0, 1, 0, 0, 0, 2], dtype=float)


@dataclass(frozen=True)
class ArbiterStageParams:
    mode: str = field(default="paper", metadata={"doc": "'paper': Sect. 4.2 rules; 'fusion': inverse-variance "
                                                 "blend of NARX and PASCKF (ours)", "choices": ["paper", "fusion"]})
    warmup_s: float = field(default=5.0, metadata={"unit": "s", "doc": "NARX only before this", "min": 0.0})
    eta_threshold: float = field(default=0.1, metadata={"doc": "PASCKF is used when eta (Eq. 28) is below this",
                                                        "min": 0.0})
    converge_timeout_s: float = field(default=10.0, metadata={"unit": "s", "doc": "NARX when the PASCKF has not "
                                                              "converged by then", "min": 0.0})
    fusion_model: Path | None = field(default=None, metadata={"doc": "fusion mode: per-class weights and in-band "
                                                              "error sigmas (default: the packaged "
                                                              "roadstream/models/fusion_v2.json, made by "
                                                              "tools/calibrate_fusion.py)"})
    highpass_hz: float = field(default=0.05, metadata={"unit": "Hz", "doc": "the PASCKF estimate is high-passed "
                                                       "like the NARX target (2nd order, causal) so both estimate "
                                                       "the same quantity", "min": 1e-4, "max": 5.0})
    settle_s: float = field(default=10.0, metadata={"unit": "s", "doc": "fusion mode: after the NARX class changes "
                                                   "the PASCKF's share ramps from 0 back to its table value over "
                                                   "this time (one class window: the class and then the filter's Q lag the road)",
                                                   "min": 0.0})
    blend_hz: float = field(default=0.1, metadata={"unit": "Hz", "doc": "fusion mode: the estimate is narx + "
                                                   "F(w diff(pasckf - narx)), F = HP/(1 - z^-1) with HP the 2nd-order "
                                                   "high-pass at this corner: while w holds, narx + w HP(pasckf - "
                                                   "narx), the PASCKF's in-band content on the NARX's level; a change "
                                                   "of w (warm-up end, class or speed) weights only the increments "
                                                   "that follow, so it moves nothing at once (kernels/arbiter.py)",
                                                   "min": 1e-3, "max": 5.0})


@dataclass(frozen=True)
class ArbiterStageState:
    arbiter: ArbiterState
    zi: np.ndarray | None  # high-pass state; None until the first valid PASCKF sample
    zi_blend: np.ndarray | None = None  # fusion: state of the blend filter F
    last_class: int = -1  # fusion: the NARX class of the last sample, and since when (ns)
    class_since_ns: int = 0
    d_prev: float = float("nan")  # fusion: the last sample's pasckf - narx (NaN: not valid)


class Arbiter(Stage):
    """Picks the NARX or the PASCKF estimate per sample, and says which (``source``).

    Input ``in`` (``road_estimate``) with the NARX and PASCKF columns. Output adds
    ``elevation`` (m), ``sigma`` (m), ``source`` (0 narx, 1 pasckf, 2 fused, 3 none — the
    /estimate/road contract), ``source_reason`` (the kernel's code: narx_warmup, pasckf,
    narx_eta, narx_unconverged, narx_invalid, fused), ``weight`` (the PASCKF's share) and
    ``road_class`` (the NARX class). Paper mode: NARX for the first 5 s, PASCKF when
    eta < 0.1, NARX otherwise and when the PASCKF has not converged within 10 s. Fusion mode
    (ours): after the same warm-up and validity rules, n + F(w diff(p - n)) (in band w p + (1 - w) n,
    out of band the NARX; see ``blend_hz``) with w the variance-minimising weight of the two in-band
    errors for the current NARX class, the speed and the PASCKF's sensor noise, ramped in over
    ``settle_s`` after the warm-up and each class change (:class:`FusionTable`, calibrated by tools/calibrate_fusion.py into
    roadstream/models/fusion_v2.json; measured: w 0 at 20 km/h on every class, where the NARX
    is far better, rising with speed to 0.4-0.6 at 70 km/h on B-D and 0.8 on E).
    """

    Params = ArbiterStageParams
    inputs = {"in": "road_estimate"}
    outputs = {"out": "road_estimate"}

    @classmethod
    def example_input(cls) -> Mapping[str, Batch]:
        n = 1500
        t = np.arange(n, dtype=np.int64) * 10_000_000
        x = np.arange(n) * 0.1
        road = 0.01 * np.sin(2 * np.pi * x / 7.0)
        eta = 0.05 + 0.1 * (np.sin(np.arange(n) / 50.0) > 0.5)
        return {"in": Batch(t, {"narx_elevation": road * 0.95, "narx_sigma": np.full(n, 2e-3),
                                "pasckf_elevation": road * 1.02, "pasckf_sigma": np.full(n, 1e-3), "eta": eta,
                                "converged": (np.arange(n) > 200).astype(float), "narx_class": np.full(n, 2.0)})}

    def _init(self, state: ArbiterStageState | None) -> None:
        p = self.params
        self.kp = ArbiterParams(mode=p.mode, warmup_s=p.warmup_s, eta_threshold=p.eta_threshold,
                                converge_timeout_s=p.converge_timeout_s)
        self.sos = butter(2, p.highpass_hz, btype="highpass", fs=100.0, output="sos")
        self.sos_blend = increment_blend_sos(p.blend_hz)
        self.fusion: FusionTable | None = None
        if p.mode == "fusion":
            path = p.fusion_model
            if path is None:
                from importlib import resources

                text = (resources.files("roadstream") / "models" / "fusion_v2.json").read_text()
            else:
                text = Path(path).read_text()
            self.fusion = FusionTable.from_json(json.loads(text), path or "roadstream/models/fusion_v2.json")
        if state is None:
            self.state, self.zi, self.zi_blend = arbiter_init_state(), None, None
            self.last_class, self.class_since_ns, self.d_prev = -1, 0, float("nan")
        else:
            self.state, self.zi = state.arbiter, None if state.zi is None else state.zi.copy()
            zb = getattr(state, "zi_blend", None)
            self.zi_blend = None if zb is None or np.shape(zb) != (1, 2) else np.array(zb, float)
            self.last_class = getattr(state, "last_class", -1)
            self.class_since_ns = getattr(state, "class_since_ns", 0)
            self.d_prev = float(getattr(state, "d_prev", float("nan")))

    @classmethod
    def can_resume(cls, snapshot: Any, params: Any = None) -> bool:
        return super().can_resume(snapshot, params)  # the mode may change across a swap: same state layout

    def _snapshot(self) -> ArbiterStageState:
        return ArbiterStageState(self.state, None if self.zi is None else self.zi.copy(),
                                 None if self.zi_blend is None else self.zi_blend.copy(), self.last_class,
                                 self.class_since_ns, self.d_prev)

    def _settled(self, t_ns: np.ndarray, ci: np.ndarray) -> np.ndarray:
        """0 -> 1 over settle_s after each change of the NARX class and after the warm-up (settle_ramp)."""
        t0 = self.state.t0_ns if self.state.started else int(t_ns[0])
        ramp, cls, since = settle_ramp(t_ns[:, None], ci[:, None], np.array([ci.size]), np.array([self.last_class]),
                                       np.array([self.class_since_ns]),
                                       np.array([t0 + int(round(self.params.warmup_s * 1e9))]), self.params.settle_s)
        self.last_class, self.class_since_ns = int(cls[0]), int(since[0])
        return ramp[:, 0]

    def _highpassed(self, zp_raw: np.ndarray, okp: np.ndarray) -> np.ndarray:
        """Paper mode: the PASCKF estimate high-passed like the NARX target (NaN where it is not valid)."""
        n = zp_raw.size
        if self.zi is None and okp.any():
            # start in the steady state of the first value: the filter's absolute level (unobservable,
            # metres off) must not ring through the high-pass
            self.zi = sosfilt_zi(self.sos) * zp_raw[np.flatnonzero(okp)[0]]
        if self.zi is None:
            return np.full(n, np.nan)
        held = np.where(okp, zp_raw, np.nan)
        idx = np.where(okp, np.arange(n), 0)
        np.maximum.accumulate(idx, out=idx)
        held = np.where(okp, zp_raw, held[idx])  # hold the last valid value through NaNs
        held = np.where(np.isfinite(held), held, zp_raw[np.flatnonzero(okp)[0]] if okp.any() else 0.0)
        zp, self.zi = sosfilt_fast(self.sos, held, self.zi)
        return np.where(okp, zp, np.nan)

    def _process_batch(self, batch: Batch) -> Batch | None:
        n = len(batch)
        if n == 0:
            return None
        zp_raw = batch["pasckf_elevation"]
        okp = np.isfinite(zp_raw)
        zn = batch["narx_elevation"]
        if self.fusion is None:
            zp = self._highpassed(zp_raw, okp)
        else:  # fusion blends the increments of pasckf - narx below instead: no 0.05 Hz pass; the kernel decides validity
            zp = np.where(okp & np.isfinite(zn), zp_raw, np.nan)
        sn = batch["narx_sigma"] if "narx_sigma" in batch else np.full(n, np.nan)
        sp = batch["pasckf_sigma"]
        cls = batch["narx_class"] if "narx_class" in batch else np.full(n, 2.0)
        ci = np.clip(np.where(np.isfinite(cls), cls, 2.0), 0, 7).astype(int)
        w = s_fused = None
        if self.fusion is not None:
            speed = batch["speed"] if "speed" in batch else np.full(n, np.nan)
            noise = batch["pasckf_sigma_acc"] if "pasckf_sigma_acc" in batch else np.full(n, np.nan)
            w, s_fused = self.fusion.lookup(ci, speed, noise)
            w = w * self._settled(batch.t_ns, ci)
        zn0 = np.where(np.isfinite(zn), zn, 0.0)
        self.state, out = arbiter_run(self.kp, self.state, batch.t_ns, zn0, zp, sp,
                                      batch["eta"], batch["converged"] > 0.5, pasckf_weight=w)
        est = out.estimate
        if self.fusion is not None:
            # the share (0 where the kernel chose the NARX: warm-up, invalid, unconverged) weights the
            # increments of d = pasckf - narx, so a change of share moves nothing at once
            share = np.where(out.source == FUSED, out.weight, 0.0)
            d = np.where(np.isfinite(zp) & (out.source != NARX_WARMUP), zp - zn0, np.nan)
            y, self.d_prev, self.zi_blend = increment_blend(self.sos_blend, share, d, self.d_prev, self.zi_blend)
            est = zn0 + y
        code = out.source.astype(int)
        source = _CONTRACT[code]
        sigma = np.where(code == PASCKF, sp, sn)
        fused = code == FUSED
        if s_fused is not None:
            sigma = np.where(fused, s_fused, sigma)  # the calibrated in-band error of the blend
        none = ~np.isfinite(zn) & (out.weight < 1.0)
        est = np.where(none, np.nan, est)
        source = np.where(none, 3.0, source)
        return batch.with_columns(elevation=est, sigma=sigma, source=source, source_reason=code.astype(float),
                                  weight=out.weight, road_class=cls)
