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
    FUSED, PASCKF, ArbiterParams, ArbiterState, FusionTable, arbiter_init_state, arbiter_run, settle_ramp,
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
    blend_hz: float = field(default=0.1, metadata={"unit": "Hz", "doc": "fusion mode: the PASCKF's share w is "
                                                   "applied to HP(pasckf - narx) at this corner (2nd order), so a "
                                                   "change of w (warm-up end, class or speed) moves only the "
                                                   "in-band difference of the two, not their tens of mm of "
                                                   "out-of-band wander", "min": 1e-3, "max": 5.0})


@dataclass(frozen=True)
class ArbiterStageState:
    arbiter: ArbiterState
    zi: np.ndarray | None  # high-pass state; None until the first valid PASCKF sample
    zi_blend: np.ndarray | None = None  # fusion: state of HP(pasckf - narx)
    last_class: int = -1  # fusion: the NARX class of the last sample, and since when (ns)
    class_since_ns: int = 0


class Arbiter(Stage):
    """Picks the NARX or the PASCKF estimate per sample, and says which (``source``).

    Input ``in`` (``road_estimate``) with the NARX and PASCKF columns. Output adds
    ``elevation`` (m), ``sigma`` (m), ``source`` (0 narx, 1 pasckf, 2 fused, 3 none — the
    /estimate/road contract), ``source_reason`` (the kernel's code: narx_warmup, pasckf,
    narx_eta, narx_unconverged, narx_invalid, fused), ``weight`` (the PASCKF's share) and
    ``road_class`` (the NARX class). Paper mode: NARX for the first 5 s, PASCKF when
    eta < 0.1, NARX otherwise and when the PASCKF has not converged within 10 s. Fusion mode
    (ours): after the same warm-up and validity rules, w p + (1 - w) n with w the variance-
    minimising weight of the two in-band errors for the current NARX class, the speed and the
    PASCKF's sensor noise (:class:`FusionTable`, calibrated by tools/calibrate_fusion.py into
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
        self.sos_blend = butter(2, p.blend_hz, btype="highpass", fs=100.0, output="sos")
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
            self.last_class, self.class_since_ns = -1, 0
        else:
            self.state, self.zi = state.arbiter, None if state.zi is None else state.zi.copy()
            zb = getattr(state, "zi_blend", None)
            self.zi_blend = None if zb is None else zb.copy()
            self.last_class = getattr(state, "last_class", -1)
            self.class_since_ns = getattr(state, "class_since_ns", 0)

    @classmethod
    def can_resume(cls, snapshot: Any, params: Any = None) -> bool:
        return super().can_resume(snapshot, params)  # the mode may change across a swap: same state layout

    def _snapshot(self) -> ArbiterStageState:
        return ArbiterStageState(self.state, None if self.zi is None else self.zi.copy(),
                                 None if self.zi_blend is None else self.zi_blend.copy(), self.last_class,
                                 self.class_since_ns)

    def _settled(self, t_ns: np.ndarray, ci: np.ndarray) -> np.ndarray:
        """0 -> 1 over settle_s after each change of the NARX class and after the warm-up (settle_ramp)."""
        t0 = self.state.t0_ns if self.state.started else int(t_ns[0])
        ramp, cls, since = settle_ramp(t_ns[:, None], ci[:, None], np.array([ci.size]), np.array([self.last_class]),
                                       np.array([self.class_since_ns]),
                                       np.array([t0 + int(round(self.params.warmup_s * 1e9))]), self.params.settle_s)
        self.last_class, self.class_since_ns = int(cls[0]), int(since[0])
        return ramp[:, 0]

    def _aligned(self, t_ns: np.ndarray, zn: np.ndarray, zp: np.ndarray) -> np.ndarray:
        """narx + HP(pasckf - narx): the PASCKF with the NARX's out-of-band content (fusion mode).

        The high-pass starts, in the steady state of the difference, at the first valid sample
        after the warm-up: the PASCKF's start-up wander (tens of cm in its first seconds) never
        enters it.
        """
        ok = np.isfinite(zp) & np.isfinite(zn)
        d = np.where(ok, zp - np.where(np.isfinite(zn), zn, 0.0), 0.0)
        out = np.full(zp.shape, np.nan)
        if self.zi_blend is None:
            t0 = self.state.t0_ns if self.state.started else int(t_ns[0]) if t_ns.size else 0
            after = ok & (t_ns - t0 >= int(round(self.params.warmup_s * 1e9)))
            if not after.any():
                return out
            i0 = int(np.flatnonzero(after)[0])
            self.zi_blend = sosfilt_zi(self.sos_blend)[:, :] * d[i0]
            d, ok, zn_part, sl = d[i0:], ok[i0:], zn[i0:], slice(i0, None)
        else:
            zn_part, sl = zn, slice(None)
        hp, self.zi_blend = sosfilt_fast(self.sos_blend, d, self.zi_blend)
        out[sl] = np.where(ok, zn_part + hp, np.nan)
        return out

    def _process_batch(self, batch: Batch) -> Batch | None:
        n = len(batch)
        if n == 0:
            return None
        zp_raw = batch["pasckf_elevation"]
        okp = np.isfinite(zp_raw)
        if self.fusion is not None:  # fusion blends HP(pasckf - narx) instead (_aligned): no 0.05 Hz pass
            zp = zp_raw
        elif self.zi is None and okp.any():
            # start in the steady state of the first value: the filter's absolute level (unobservable,
            # metres off) must not ring through the high-pass
            self.zi = sosfilt_zi(self.sos) * zp_raw[np.flatnonzero(okp)[0]]
        if self.fusion is not None:
            pass
        elif self.zi is None:
            zp = np.full(n, np.nan)
        else:
            held = np.where(okp, zp_raw, np.nan)
            idx = np.where(okp, np.arange(n), 0)
            np.maximum.accumulate(idx, out=idx)
            held = np.where(okp, zp_raw, held[idx])  # hold the last valid value through NaNs
            held = np.where(np.isfinite(held), held, zp_raw[np.flatnonzero(okp)[0]] if okp.any() else 0.0)
            zp, self.zi = sosfilt_fast(self.sos, held, self.zi)
            zp = np.where(okp, zp, np.nan)
        zn = batch["narx_elevation"]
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
            zp = self._aligned(batch.t_ns, zn, zp_raw)  # the blend's high-pass replaces the 0.05 Hz one
        self.state, out = arbiter_run(self.kp, self.state, batch.t_ns, np.where(np.isfinite(zn), zn, 0.0), zp, sp,
                                      batch["eta"], batch["converged"] > 0.5, pasckf_weight=w)
        code = out.source.astype(int)
        source = _CONTRACT[code]
        sigma = np.where(code == PASCKF, sp, sn)
        fused = code == FUSED
        if s_fused is not None:
            sigma = np.where(fused, s_fused, sigma)  # the calibrated in-band error of the blend
        est = out.estimate
        none = ~np.isfinite(zn) & (out.weight < 1.0)
        est = np.where(none, np.nan, est)
        source = np.where(none, 3.0, source)
        return batch.with_columns(elevation=est, sigma=sigma, source=source, source_reason=code.astype(float),
                                  weight=out.weight, road_class=cls)
