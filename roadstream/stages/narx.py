"""NARX stage: closed-loop road estimate and the sliding-window road class (Qian et al. 2024, Sect. 3)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage
from roadstream.kernels.narx import NarxModel, NarxState, car_inputs, load_model, narx_init_state, narx_run
from roadstream.kernels.online_id import OnlineIdState, online_id_init, online_id_step
from roadstream.kernels.road_class import RoadClassParams, RoadClassState, road_class_init_state, road_class_run
from roadstream.kernels.road_inverse import (
    RoadInverseParams,
    RoadInverseState,
    road_inverse_init,
    road_inverse_run,
    suspension_law,
)

from ._delay import delay_merge, flush_held
from .pasckf import IdentifyParams, online_id_params, report_identification

NEW = ("narx_elevation", "narx_sigma", "narx_class", "narx_gq", "narx_net", "inverse_elevation", "narx_guard")
ESTIMATORS = ("inverse", "narx", "guarded")


@dataclass(frozen=True)
class NarxParams(IdentifyParams):
    model: Path | None = field(default=None, metadata={"doc": "NARX model file (JSON); default: the packaged "
                                                       "roadstream/models/narx_v3.json (trained on 60 population "
                                                       "cars at 20-90 km/h through car_inputs; narx_v1.json: the "
                                                       "paper's nominal car at 30 km/h)"})
    estimator: str = field(default="inverse", metadata={
        "doc": "what narx_elevation carries: 'inverse' (Eq. 5 inverted with the identified car's ms/mu and kt/mu: "
               "roadstream/kernels/road_inverse.py; in-band R^2 0.98-0.99 where the net gives 0.62-0.98, "
               "docs/narx.md), 'narx' (the network, the paper's method) or 'guarded' (the network, replaced by the "
               "inverse wherever the two part by more than guard_m over guard_s)", "choices": list(ESTIMATORS)})
    measurement_delay: int = field(default=1, metadata={"unit": "samples", "doc": "the sensors' anti-alias delay "
                                                        "(as the pasckf stage's): the inverse at sample k is the "
                                                        "road at k - measurement_delay; 0 for sensors without one "
                                                        "(the twin protocol)", "min": 0, "max": 10})
    blend_hz: float = field(default=8.0, metadata={"unit": "Hz", "doc": "the inverse's complementary mode once "
                                                   "a car is identified (or the run started on a stored car, "
                                                   "vehicle.start_from) and an acc_unsprung sample was filled: "
                                                   "below this the wheel's motion comes from acc_sprung and the "
                                                   "identified force law, not from the double integral of "
                                                   "acc_unsprung (roadstream/kernels/road_inverse.py); 0: off",
                                                   "min": 0.0, "max": 24.0})
    guard_m: float = field(default=0.01, metadata={"unit": "m", "doc": "'guarded': the rms difference of network "
                                                   "and inverse beyond which the network is not trusted",
                                                   "min": 1e-4, "max": 1.0})
    guard_s: float = field(default=1.0, metadata={"unit": "s", "doc": "'guarded': the window of that rms",
                                                  "min": 0.05, "max": 60.0})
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
    inverse: RoadInverseState | None = None
    online: OnlineIdState | None = None
    guard: np.ndarray | None = None  # the last guard window of squared differences
    inv_hist: np.ndarray | None = None  # the inverse's last (delay_samples - measurement_delay) samples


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
        p = self.params
        self.model: NarxModel = load_model(p.model)
        self.class_params = RoadClassParams(window_s=p.class_window_s,
                                            update_every=max(1, int(round(p.class_update_s / 0.01))),
                                            initial_class=p.initial_class, phase=p.class_phase)
        by_class = self.model.metadata.get("val_residual_std_by_class_m", {}) if isinstance(
            self.model.metadata, dict) else {}
        self.sigma_by_class = np.array([float(by_class.get(c, self.model.residual_std_m)) for c in "ABCDEFGH"])
        self.nominal = self.context.vehicle_params() if self.context.vehicle_params_path is not None else None
        ref = (self.model.metadata.get("car_inputs") or {}).get("reference") if isinstance(
            self.model.metadata, dict) else None
        self.reference = None if ref is None else (float(ref["ms_mu"]), float(ref["kt_mu"]))
        self.inv_params = RoadInverseParams(hp_hz=self.model.hp_hz, fs=1.0 / self.model.dt, blend_hz=p.blend_hz)
        self.identifying = p.identify_s > 0
        self.id_params = online_id_params(self) if self.identifying else None
        self.n_guard = max(1, int(round(p.guard_s / self.model.dt)))
        # the inverse answers measurement_delay samples late, the rows are held model.delay_samples:
        # an inverse sample waits the difference (a sensor with less delay than the model assumes)
        self.inv_shift = max(0, self.model.delay_samples - p.measurement_delay)
        if state is None:
            self.narx, self.rc, self.held = narx_init_state(self.model), road_class_init_state(self.class_params), None
            self.inverse, self.online, self.guard = road_inverse_init(self.inv_params), None, None
            self.inv_hist = np.zeros(self.inv_shift)
        else:
            self.narx, self.rc, self.held = state.narx, state.road_class, state.held
            self.inverse = state.inverse or road_inverse_init(self.inv_params)
            self.online, self.guard = state.online, state.guard
            self.inv_hist = state.inv_hist if state.inv_hist is not None else np.zeros(self.inv_shift)
        if self.identifying and self.online is None:
            self.online = online_id_init(self.id_params)

    def _snapshot(self) -> NarxStageState:
        return NarxStageState(self.narx, self.rc, self.held, self.inverse, self.online, self.guard, self.inv_hist)

    def _car(self) -> tuple[float, float]:
        """(ms/mu, kt/mu) of the car in use: identified, else the vehicle file's, else the model's reference."""
        cur = None if self.online is None else self.online.current
        if cur is not None:
            return cur.coefficients["ms/mu"], cur.coefficients["kt/mu"]
        v = self.nominal
        if v is not None:
            return v.ms / v.mu, v.kt / v.mu
        return self.reference if self.reference is not None else (400.0 / 70.0, 200000.0 / 70.0)

    def _estimate(self, a_s: np.ndarray, a_u: np.ndarray, car: tuple[float, float],
                  filled: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(network, inverse) estimates of one gap-free stretch driven by ``car`` (ms/mu, kt/mu)."""
        net_in = a_s if self.reference is None else car_inputs(a_s, a_u, car, self.reference)
        self.narx, y_net = narx_run(self.model, self.narx, net_in, a_u)
        law, mask = None, None
        if self.inv_params.blend_hz > 0:  # the complementary mode's terms run on the file's law until identified,
            cur = None if self.online is None else self.online.current  # and it opens only with an identified one
            law = suspension_law(cur if cur is not None else self.nominal)  # (a stored car is one from the start)
            known = cur is not None or (self.nominal is not None and self.context.vehicle_identified)
            mask = filled if known else np.zeros(a_s.size)
        self.inverse, y_inv = road_inverse_run(self.inv_params, self.inverse, a_s, a_u, car, filled=mask, law=law)
        return y_net, y_inv

    def _guarded(self, y_net: np.ndarray, y_inv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The network where it stays within guard_m (rms over guard_s) of the inverse, else the inverse."""
        d2 = (y_net - y_inv) ** 2
        prev = self.guard if self.guard is not None else np.zeros(0)
        allv = np.concatenate([prev, d2])
        c = np.concatenate([[0.0], np.cumsum(allv)])
        k = np.arange(prev.size, allv.size)
        lo = np.maximum(k + 1 - self.n_guard, 0)
        rms = np.sqrt((c[k + 1] - c[lo]) / (k + 1 - lo))
        self.guard = allv[-self.n_guard:]
        bad = rms > self.params.guard_m
        return np.where(bad, y_inv, y_net), bad.astype(float)

    def _process_batch(self, batch: Batch) -> Batch | None:
        if len(batch) == 0:
            return None
        a_s, a_u = batch["acc_sprung"], batch["acc_unsprung"]
        gap = batch["gap"] if "gap" in batch else np.zeros(len(batch))
        filled = batch["filled"] if "filled" in batch else np.zeros(len(batch))
        gaps = set(np.flatnonzero(gap > 0).tolist())
        car = self._car()  # the car in use before this batch
        switches: list[tuple[int, tuple[float, float]]] = []
        if self.identifying:
            self.online, events = online_id_step(self.id_params, self.online, a_s, a_u,
                                                 self.nominal if self.nominal is not None else _nominal(),
                                                 filled=batch["filled"] if "filled" in batch else None)
            for off, res, accepted in events:
                report_identification(self, self.online.n - len(batch) + off, res, accepted)
                if accepted:
                    switches.append((off, (res.coefficients["ms/mu"], res.coefficients["kt/mu"])))
        bounds = sorted({0, len(batch), *gaps, *(off for off, _c in switches if off < len(batch))})
        nets, invs = [], []
        for i0, i1 in zip(bounds[:-1], bounds[1:], strict=True):
            if i0 in gaps:
                self.narx = narx_init_state(self.model)  # a gap: the delay lines hold stale samples
                self.inverse = road_inverse_init(self.inv_params)
            for off, c in switches:  # the car at this stretch (switches at its start included)
                if off <= i0:
                    car = c
            y_net, y_inv = self._estimate(a_s[i0:i1], a_u[i0:i1], car, filled[i0:i1])
            nets.append(y_net)
            invs.append(y_inv)
        y_net, y_inv = np.concatenate(nets), np.concatenate(invs)
        if self.inv_shift:
            allv = np.concatenate([self.inv_hist, y_inv])
            y_inv, self.inv_hist = allv[:len(y_inv)], allv[len(y_inv):]
        est = self.params.estimator
        if est == "inverse":
            y, guard = y_inv, np.ones(len(batch))
        elif est == "narx":
            y, guard = y_net, np.zeros(len(batch))
        else:
            y, guard = self._guarded(y_net, y_inv)
        self.rc, cls = road_class_run(self.class_params, self.rc, y, batch["speed"])
        ci = np.where(cls.class_index >= 0, cls.class_index, "ABCDEFGH".index(self.params.initial_class))
        new = {"narx_elevation": y, "narx_sigma": self.sigma_by_class[ci], "narx_class": ci.astype(float),
               "narx_gq": np.asarray(cls.gq, float), "narx_net": y_net, "inverse_elevation": y_inv,
               "narx_guard": guard}
        self.held, out = delay_merge(self.held, batch, new, self.model.delay_samples)
        return out if len(out) else None

    def _flush(self) -> dict[str, Batch]:
        out = flush_held(self.held, NEW)
        self.held = None
        return {} if out is None else {"out": out}


def _nominal() -> Any:
    from roadstream.physics.vehicle import VehicleParams

    return VehicleParams()

