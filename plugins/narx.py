"""NARX stage: closed-loop road estimate and the sliding-window road class (Qian et al. 2024, Sect. 3)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage
from roadstream.kernels.narx import NarxModel, NarxState, load_model, narx_init_state, narx_run
from roadstream.kernels.road_class import RoadClassParams, RoadClassState, road_class_init_state, road_class_run

from ._delay import delay_merge, flush_held

NEW = ("narx_elevation", "narx_sigma", "narx_class", "narx_gq")


@dataclass(frozen=True)
class NarxParams:
    model: Path | None = field(default=None, metadata={"doc": "NARX model file (JSON); default: the packaged "
                                                       "roadstream/models/narx_v2.json (trained at 20-70 km/h; "
                                                       "narx_v1.json: at 30 km/h only, as the paper)"})
    class_window_s: float = field(default=10.0, metadata={"unit": "s", "doc": "sliding window of the road-class "
                                                          "estimate", "min": 1.0})
    class_update_s: float = field(default=1.0, metadata={"unit": "s", "doc": "how often the class is re-fitted",
                                                         "min": 0.01})
    initial_class: str = field(default="C", metadata={"doc": "class assumed before the first fit",
                                                      "choices": list("ABCDEFGH")})
    class_phase: int = field(default=0, metadata={"unit": "samples", "doc": "offset of the class fits: after sample "
                                                  "g when (g + 1 + class_phase) is a multiple of the update interval "
                                                  "(fleet-ingest gives each vehicle its own, so a thousand cars do "
                                                  "not all fit in one tick)", "min": 0})


@dataclass(frozen=True)
class NarxStageState:
    narx: NarxState
    road_class: RoadClassState
    held: Batch | None


class Narx(Stage):
    """Closed-loop NARX road estimate with a sliding-window ISO 8608 class (which feeds the PASCKF).

    Input ``in`` (``road_estimate``): acc_sprung, acc_unsprung, speed, gap. Output adds
    ``narx_elevation`` (m; the road high-passed at the model's ``hp_hz`` in time),
    ``narx_sigma`` (the model's validation residual for the current class, m),
    ``narx_class`` (0 = A ... 7 = H) and ``narx_gq`` (that class's Gd(n0), m^3).
    The network answers one sample late (its acceleration delays 0:2 see the current sample
    through the sensors' anti-alias delay), so the stage holds one row back and emits every
    row with the estimate of its own instant. A ``gap`` resets the network's delay lines.
    Inference needs numpy and numba only, no torch.
    """

    Params = NarxParams
    inputs = {"in": "road_estimate"}
    outputs = {"out": "road_estimate"}

    @classmethod
    def example_input(cls) -> Mapping[str, Batch]:
        from roadstream.scenarios import get_scenario, simulate

        d = simulate(get_scenario("P2"), seed=5, duration_s=15.0)
        n = d.t_ns.size
        return {"in": Batch(d.t_ns, {"acc_sprung": d.suspension["acc_sprung"],
                                     "acc_unsprung": d.suspension["acc_unsprung"], "speed": d.truth["speed"],
                                     "distance": d.truth["distance"], "gap": np.zeros(n)})}

    def _init(self, state: NarxStageState | None) -> None:
        self.model: NarxModel = load_model(self.params.model)
        self.class_params = RoadClassParams(window_s=self.params.class_window_s,
                                            update_every=max(1, int(round(self.params.class_update_s / 0.01))),
                                            initial_class=self.params.initial_class, phase=self.params.class_phase)
        by_class = self.model.metadata.get("val_residual_std_by_class_m", {}) if isinstance(
            self.model.metadata, dict) else {}
        self.sigma_by_class = np.array([float(by_class.get(c, self.model.residual_std_m)) for c in "ABCDEFGH"])
        if state is None:
            self.narx, self.rc, self.held = narx_init_state(self.model), road_class_init_state(self.class_params), None
        else:
            self.narx, self.rc, self.held = state.narx, state.road_class, state.held

    @classmethod
    def can_resume(cls, snapshot: Any, params: Any = None) -> bool:
        # a new model file keeps the delay lines (same layout for every 0:2 / 1:2 NARX)
        return super().can_resume(snapshot, params)

    def _snapshot(self) -> NarxStageState:
        return NarxStageState(self.narx, self.rc, self.held)

    def _process_batch(self, batch: Batch) -> Batch | None:
        if len(batch) == 0:
            return None
        a_s, a_u = batch["acc_sprung"], batch["acc_unsprung"]
        gap = batch["gap"] if "gap" in batch else np.zeros(len(batch))
        ys = []
        starts = [0, *np.flatnonzero(gap > 0).tolist(), len(batch)]
        for i0, i1 in zip(starts[:-1], starts[1:]):
            if i1 <= i0:
                continue
            if i0 > 0 or gap[0] > 0:
                self.narx = narx_init_state(self.model)  # a gap: the delay lines hold stale samples
            self.narx, y = narx_run(self.model, self.narx, a_s[i0:i1], a_u[i0:i1])
            ys.append(y)
        y = np.concatenate(ys)
        self.rc, cls = road_class_run(self.class_params, self.rc, y, batch["speed"])
        ci = np.where(cls.class_index >= 0, cls.class_index, "ABCDEFGH".index(self.params.initial_class))
        new = {"narx_elevation": y, "narx_sigma": self.sigma_by_class[ci], "narx_class": ci.astype(float),
               "narx_gq": np.asarray(cls.gq, float)}
        self.held, out = delay_merge(self.held, batch, new, self.model.delay_samples)
        return out if len(out) else None

    def _flush(self) -> dict[str, Batch]:
        out = flush_held(self.held, NEW)
        self.held = None
        return {} if out is None else {"out": out}
