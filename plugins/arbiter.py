"""Arbiter stage: which estimate to trust, per sample (Qian et al. 2024, Sect. 4.2), or a fusion of both."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from scipy.signal import butter, sosfilt, sosfilt_zi

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage
from roadstream.kernels.arbiter import FUSED, PASCKF, ArbiterParams, ArbiterState, arbiter_init_state, arbiter_run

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
                                                              "roadstream/models/fusion_v1.json, made by "
                                                              "tools/calibrate_fusion.py)"})
    highpass_hz: float = field(default=0.05, metadata={"unit": "Hz", "doc": "the PASCKF estimate is high-passed "
                                                       "like the NARX target (2nd order, causal) so both estimate "
                                                       "the same quantity", "min": 1e-4, "max": 5.0})


@dataclass(frozen=True)
class ArbiterStageState:
    arbiter: ArbiterState
    zi: np.ndarray | None  # high-pass state; None until the first valid PASCKF sample


class Arbiter(Stage):
    """Picks the NARX or the PASCKF estimate per sample, and says which (``source``).

    Input ``in`` (``road_estimate``) with the NARX and PASCKF columns. Output adds
    ``elevation`` (m), ``sigma`` (m), ``source`` (0 narx, 1 pasckf, 2 fused, 3 none — the
    /estimate/road contract), ``source_reason`` (the kernel's code: narx_warmup, pasckf,
    narx_eta, narx_unconverged, narx_invalid, fused), ``weight`` (the PASCKF's share) and
    ``road_class`` (the NARX class). Paper mode: NARX for the first 5 s, PASCKF when
    eta < 0.1, NARX otherwise and when the PASCKF has not converged within 10 s. Fusion mode
    (ours): after the same warm-up and validity rules, w p + (1 - w) n with w the variance-
    minimising weight of the two in-band errors for the current NARX class (calibrated by
    tools/calibrate_fusion.py; measured: w ~ 0 on classes A-D, where the NARX is far better,
    ~0.5 on E, where both err by ~2 cm).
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
        self.w_class = self.s_fused = None
        if p.mode == "fusion":
            path = p.fusion_model
            if path is None:
                from importlib import resources

                text = (resources.files("roadstream") / "models" / "fusion_v1.json").read_text()
            else:
                text = Path(path).read_text()
            classes = json.loads(text)["classes"]
            self.w_class = np.array([classes.get(c, classes["E"])["w_pasckf"] for c in "ABCDEFGH"])
            self.s_fused = np.array([classes.get(c, classes["E"])["sigma_fused_m"] for c in "ABCDEFGH"])
        if state is None:
            self.state, self.zi = arbiter_init_state(), None
        else:
            self.state, self.zi = state.arbiter, None if state.zi is None else state.zi.copy()

    @classmethod
    def can_resume(cls, snapshot: Any, params: Any = None) -> bool:
        return super().can_resume(snapshot, params)  # the mode may change across a swap: same state layout

    def _snapshot(self) -> ArbiterStageState:
        return ArbiterStageState(self.state, None if self.zi is None else self.zi.copy())

    def _process_batch(self, batch: Batch) -> Batch | None:
        n = len(batch)
        if n == 0:
            return None
        zp_raw = batch["pasckf_elevation"]
        okp = np.isfinite(zp_raw)
        if self.zi is None and okp.any():
            # start in the steady state of the first value: the filter's absolute level (unobservable,
            # metres off) must not ring through the high-pass
            self.zi = sosfilt_zi(self.sos) * zp_raw[np.flatnonzero(okp)[0]]
        if self.zi is None:
            zp = np.full(n, np.nan)
        else:
            held = np.where(okp, zp_raw, np.nan)
            idx = np.where(okp, np.arange(n), 0)
            np.maximum.accumulate(idx, out=idx)
            held = np.where(okp, zp_raw, held[idx])  # hold the last valid value through NaNs
            held = np.where(np.isfinite(held), held, zp_raw[np.flatnonzero(okp)[0]] if okp.any() else 0.0)
            zp, self.zi = sosfilt(self.sos, held, zi=self.zi)
            zp = np.where(okp, zp, np.nan)
        zn = batch["narx_elevation"]
        sn = batch["narx_sigma"] if "narx_sigma" in batch else np.full(n, np.nan)
        sp = batch["pasckf_sigma"]
        cls = batch["narx_class"] if "narx_class" in batch else np.full(n, 2.0)
        ci = np.clip(np.where(np.isfinite(cls), cls, 2.0), 0, 7).astype(int)
        w = None if self.w_class is None else self.w_class[ci]
        self.state, out = arbiter_run(self.kp, self.state, batch.t_ns, np.where(np.isfinite(zn), zn, 0.0), zp, sp,
                                      batch["eta"], batch["converged"] > 0.5, pasckf_weight=w)
        code = out.source.astype(int)
        source = _CONTRACT[code]
        sigma = np.where(code == PASCKF, sp, sn)
        fused = code == FUSED
        if self.s_fused is not None:
            sigma = np.where(fused, self.s_fused[ci], sigma)  # the calibrated in-band error of the blend
        est = out.estimate
        none = ~np.isfinite(zn) & (out.weight < 1.0)
        est = np.where(none, np.nan, est)
        source = np.where(none, 3.0, source)
        return batch.with_columns(elevation=est, sigma=sigma, source=source, source_reason=code.astype(float),
                                  weight=out.weight, road_class=cls)
