"""Run every estimator of the paper (and ours) over a simulated drive, and score them.

Estimators (all causal unless stated):

* ``sckf``         — the constant-Q SCKF (class C Q), the paper's baseline (the vehicle file, no identification)
* ``narx``         — the paper's closed-loop NARX network (narx_v1: the nominal car at 30 km/h; road
  high-passed at 0.05 Hz in time), no identification
* ``bp``           — the paper's BP network (static MLP on the same acceleration inputs)
* ``narx_pasckf``  — the paper's method: that NARX, a PASCKF whose Q it scales (Eq. 26-27), the paper's
  arbiter (Sect. 4.2); the vehicle file, no identification
* ``inverse``      — the shipped NARX stage's road (its defaults: Eq. 5 inverted with the car identified online)
* ``pasckf``       — the shipped PASCKF stage (Q from that stage's class, the car identified online)
* ``fusion``       — the shipped chain: both blended by our fusion mode (the graphs' default)
* ``smoother``     — square-root cubature RTS smoother (offline, non-causal; ours) on the shipped chain

All run through the same stage shells as the live graph (plugins/), on the sensor streams
of :func:`roadstream.scenarios.simulate`, so these figures are the system's, not a
side implementation's. Metrics M1-M4 of EVALUATION.md (roadstream.analysis.metrics).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from .analysis.metrics import m1_paper, m2_inband, m3_class_accuracy, m4_iri_error
from .core.batch import Batch
from .scenarios import Drive

__all__ = ["ESTIMATORS", "run_estimators", "score", "EstimatorRun"]

ESTIMATORS = ("sckf", "narx", "bp", "narx_pasckf", "inverse", "pasckf", "fusion", "smoother")
PAPER_NARX = {"estimator": "narx", "model": None, "identify_s": 0.0}  # model: narx_v1.json (set below)


@dataclass(frozen=True)
class EstimatorRun:
    estimates: dict[str, np.ndarray]  # name -> (N,) aligned with drive.t_ns, NaN where none
    source_share: dict[str, float]  # hybrid: share of samples from the PASCKF


def _run(stage: Any, b: Batch) -> Batch:
    parts = [stage.process({"in": b}).get("out"), stage.flush().get("out")]
    return Batch.concat([p for p in parts if p is not None])


def run_estimators(drive: Drive, which: tuple[str, ...] = ESTIMATORS,
                   smoother_params: Mapping[str, Any] | None = None,
                   narx_params: Mapping[str, Any] | None = None) -> EstimatorRun:
    from roadstream.stages.arbiter import Arbiter
    from roadstream.stages.narx import Narx
    from roadstream.stages.pasckf import Pasckf, Sckf

    from .core.stage import StageContext

    n = drive.t_ns.size
    sigma = drive.scenario.noise_sigma
    b = Batch(drive.t_ns, {"acc_sprung": drive.suspension["acc_sprung"],
                           "acc_unsprung": drive.suspension["acc_unsprung"], "speed": drive.truth["speed"],
                           "distance": drive.truth["distance"], "gap": np.zeros(n)})
    est: dict[str, np.ndarray] = {}
    share: dict[str, float] = {}
    ctx = StageContext(stage_id="eval")
    veh = drive.vehicle

    def vehicle_ctx() -> StageContext:
        import tempfile
        from pathlib import Path

        import yaml

        tmp = Path(tempfile.mkdtemp(prefix="rs-eval-")) / "vehicle.yaml"
        tmp.write_text(yaml.safe_dump(veh.to_dict()))
        return StageContext(stage_id="eval", vehicle_params_path=tmp)

    vctx = vehicle_ctx()
    # the twin protocol has no anti-alias filter: no measurement delay to pair (EVALUATION.md section 2)
    delay = 0 if drive.scenario.twin else 1
    need_stage = {"inverse", "pasckf", "fusion", "smoother"} & set(which)
    nb = _run(Narx({"measurement_delay": delay, **(narx_params or {})}, context=vctx), b) if need_stage else None
    if "inverse" in which and nb is not None:
        est["inverse"] = nb["narx_elevation"]
    if {"narx", "narx_pasckf"} & set(which):  # the paper's chain: its network, the file's car
        from importlib import resources

        v1 = resources.files("roadstream") / "models" / "narx_v1.json"
        paper = _run(Narx({**PAPER_NARX, "model": str(v1)}, context=vctx), b)
        est["narx"] = paper["narx_elevation"]
        if "narx_pasckf" in which:
            pp = _run(Pasckf({"sigma_acc": sigma, "measurement_delay": delay, "identify_s": 0.0,
                              "sigma_acc_auto": False}, context=vctx), paper)
            ab = _run(Arbiter({"mode": "paper"}, context=ctx), pp)
            est["narx_pasckf"] = ab["elevation"]
            share["narx_pasckf"] = float(np.nanmean(ab["weight"]))
    if "sckf" in which:
        est["sckf"] = _run(Sckf({"sigma_acc": sigma, "class_source": "fixed", "measurement_delay": delay},
                                  context=vctx), b)["sckf_elevation"]
    if {"pasckf", "fusion"} & set(which) and nb is not None:
        pb = _run(Pasckf({"sigma_acc": sigma, "measurement_delay": delay}, context=vctx), nb)
        est["pasckf"] = pb["pasckf_elevation"]
        if "fusion" in which:
            ab = _run(Arbiter({"mode": "fusion"}, context=ctx), pb)
            est["fusion"] = ab["elevation"]
            share["fusion"] = float(np.nanmean(ab["weight"]))
    if "bp" in which:
        from .kernels.bp import bp_init_state, bp_run, load_bp_model

        m = load_bp_model()
        _, y = bp_run(m, bp_init_state(m), drive.suspension["acc_sprung"], drive.suspension["acc_unsprung"])
        d = int(m.delay_samples)
        est["bp"] = np.concatenate([y[d:], np.full(d, np.nan)])
    if "smoother" in which:
        # the shipped smoother stage with its defaults (20 s lag, Q from the NARX class, two bias states,
        # the car identified from the first 30 s); smoother_params overrides them
        from roadstream.stages.smoother import Smoother

        sm = Smoother({"sigma_acc": sigma, "measurement_delay": delay, **(smoother_params or {})}, context=vctx)
        est["smoother"] = _run(sm, nb)["smoother_elevation"]
    return EstimatorRun(est, share)


def smooth(drive: Drive, measurement_delay: int = 1) -> np.ndarray:
    """Offline square-root cubature RTS smoother over the whole drive (estimate per sample)."""
    from .kernels.road_model import class_gq
    from .kernels.sckf import SckfParams, sckf_init
    from .kernels.sckf_numba import sckf_run_traced
    from .kernels.smoother import srcks_smooth

    s = drive.scenario.noise_sigma
    p = SckfParams(vehicle=drive.vehicle, sigma_acc=(s, s), gq_nominal=class_gq("C"), estimate_bias=False)
    z = np.stack([drive.suspension["acc_sprung"], drive.suspension["acc_unsprung"]], axis=1)
    d = measurement_delay
    _, _, trace = sckf_run_traced(sckf_init(p), drive.t_ns[: z.shape[0] - d], z[d:], drive.truth["speed"][:-d or None],
                                  p)
    out = srcks_smooth(trace, p)
    return np.concatenate([out.x[:, 4], np.full(d, np.nan)])


def score(drive: Drive, estimate: np.ndarray) -> dict[str, Any]:
    """M1-M4 of one estimate against the drive's truth (NaN samples excluded and counted)."""
    ok = np.isfinite(estimate)
    t = (drive.t_ns[ok] - drive.t_ns[0]) / 1e9
    d, z, e = drive.truth["distance"][ok], drive.truth["elevation"][ok], estimate[ok]
    out: dict[str, Any] = {"missing": int((~ok).sum())}
    out["M1"] = m1_paper(t, z, e).to_dict()
    out["M2"] = m2_inband(d, z, e).to_dict()
    if d[-1] - d[0] >= 100:
        out["M3"] = m3_class_accuracy(d, z, e).to_dict()
        out["M3"].pop("segments", None)
    if d[-1] - d[0] >= 200:
        m4 = m4_iri_error(d, z, e).to_dict()
        m4.pop("segments", None)
        out["M4"] = m4
    return out


def score_per_class(drive: Drive, estimate: np.ndarray, edge_m: float = 5.0) -> dict[str, float]:
    """In-band R^2 (M2) within each route segment of a single class (from t = 5 s)."""
    res: dict[str, float] = {}
    cls = np.asarray(drive.truth["road_class"])
    t = (drive.t_ns - drive.t_ns[0]) / 1e9
    for c in dict.fromkeys(cls.tolist()):
        sel = (cls == c) & (t >= 5.0) & np.isfinite(estimate)
        if sel.sum() < 200:
            continue
        res[str(c)] = m2_inband(drive.truth["distance"][sel], drive.truth["elevation"][sel], estimate[sel],
                                edge_m=edge_m).r2
    return res
