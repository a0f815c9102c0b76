"""Arbiter stage: which estimate to trust, per sample (Qian et al. 2024, Sect. 4.2), or a fusion of both."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage
from roadstream.kernels.arbiter import load_fusion_table
from roadstream.kernels.arbiter_rules import ArbiterLanes, arbiter_lanes_init, arbiter_setup, arbiter_step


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
                                                   "this time (one class window: the class and then the filter's Q "
                                                   "lag the road)",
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
    arbiter: ArbiterLanes  # one lane (roadstream.kernels.arbiter_rules)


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
    ``settle_s`` after the warm-up and each class change (:class:`FusionTable`, calibrated by
    tools/calibrate_fusion.py into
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

    # 2: the kernel's lane state; 3: + hp_last (the paper high-pass holds a missing value across batches);
    # older snapshots: a fresh arbiter, the swap reports it
    state_version = 3

    def _init(self, state: ArbiterStageState | None) -> None:
        p = self.params
        self.setup = arbiter_setup(p, load_fusion_table(p.fusion_model) if p.mode == "fusion" else None)
        self.state = arbiter_lanes_init(1) if state is None else state.arbiter

    @classmethod
    def can_resume(cls, snapshot: Any, params: Any = None) -> bool:
        return super().can_resume(snapshot, params)  # the mode may change across a swap: same state layout

    def _snapshot(self) -> ArbiterStageState:
        return ArbiterStageState(self.state)  # the kernel never modifies a state: no copy needed

    def _process_batch(self, batch: Batch) -> Batch | None:
        n = len(batch)
        if n == 0:
            return None
        nan = np.full(n, np.nan)
        cols = {k: batch[k][:, None] for k in ("pasckf_elevation", "narx_elevation", "pasckf_sigma", "eta",
                                               "converged")}
        for k, default in (("narx_sigma", nan), ("narx_class", np.full(n, 2.0)), ("speed", nan),
                           ("pasckf_sigma_acc", nan)):
            cols[k] = (batch[k] if k in batch else default)[:, None]
        cols["t_ns"] = batch.t_ns[:, None]
        self.state, out = arbiter_step(self.setup, self.state, cols, np.array([n], np.int64))
        return batch.with_columns(**{k: v[:, 0] for k, v in out.items()})
