"""The PASCKF after a NaN storm, a 10 s dropout and a step in sensor bias: it re-initialises where it must and
re-converges; how long that takes is measured here (issue 13 item 3; the figures are in docs/RELIABILITY.md).

A simulated drive (P1, C road, 36 km/h, 200 s) goes through the resampler and the NARX as in the graphs;
the faults are injected into the accelerations between the NARX and the PASCKF (the stage under test,
shipped params, online identification on):

* NaN storm, 40-43 s: 60 % of the samples of each channel NaN, at random;
* dropout, 70-80 s: no rows at all, the first row after it flagged ``gap`` (what the resampler emits);
* bias step at 110 s: +0.2 m/s^2 on both accelerations from then on (a 1.2 degree tilt of the sensor).

Two measures per fault, from the end of the fault (the step's time for the bias):

* ``flag``: until the filter's own detector says ``converged`` and keeps saying it up to the next fault;
* ``error``: until its in-band error against the truth (0.33-20 Hz, 0.5-30 m at 10 m/s, causal band-pass
  of the error, 1 s windows) is within 1.5 x + 5 % of the fault-free run's in the same window, and stays so.

Run with ``RELIABILITY_JSON=path`` to write the figures.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import butter, sosfilt

from roadstream.core.batch import Batch
from roadstream.core.stage import StageContext

REPO = Path(__file__).resolve().parents[2]
VEHICLE = REPO / "config" / "vehicle.yaml"
DURATION = 200.0
NAN_STORM = (40.0, 43.0)
DROPOUT = (70.0, 80.0)
BIAS_AT, BIAS = 110.0, 0.2

# bounds: about twice the worst of six drives (seeds 1-6, docs/RELIABILITY.md has the figures), with the reasons
BOUNDS = {
    # no re-initialisation (NaN samples are predicted over, never used): the detector never drops; the error
    # is back within the fault-free run's after a few seconds; measured flag 0 s, error 0-7 s
    "nan_storm": {"flag": 2.0, "error": 15.0},
    # a re-initialisation (the gap is longer than max_gap_s, 1 s): the detector needs nis_window (1 s) of samples
    # after it, the error the filter's transient from its prior; measured flag 0.98 s, error 0-7 s
    "dropout": {"flag": 3.0, "error": 15.0},
    # no re-initialisation: the input high-pass (2nd order, 0.02 Hz) passes the step and forgets it over tens of
    # seconds, the innovations are out of the detector's band until the residual is below the sensor noise;
    # in band the estimate is hurt less; measured flag 27-30 s, error 3-25 s (0.5 m/s^2: flag ~50 s)
    "bias_step": {"flag": 60.0, "error": 50.0},
}


def ctx(sid: str) -> StageContext:
    return StageContext(stage_id=sid, vehicle_params_path=VEHICLE)


def run(stage, batch: Batch) -> Batch:
    out = [stage.process({"in": batch}).get("out"), stage.flush().get("out")]
    return Batch.concat([b for b in out if b is not None and len(b)])


@pytest.fixture(scope="module")
def drive():
    from roadstream.scenarios import get_scenario, simulate
    from roadstream.stages.narx import Narx
    from roadstream.stages.resampler import Resampler

    d = simulate(get_scenario("P1"), seed=4, duration_s=DURATION)
    r = Resampler(None, context=ctx("align"))
    o = [r.process({"suspension": Batch(d.t_ns, dict(d.suspension)), "speed": Batch(d.speed_t_ns, {"speed": d.speed}),
                    "gps": Batch(d.gps_t_ns, dict(d.gps))}).get("out"), r.flush().get("out")]
    aligned = Batch.concat([b for b in o if b is not None])
    return d, run(Narx(None, context=ctx("narx")), aligned)


def inject(b: Batch) -> Batch:
    t = b.t_ns / 1e9
    a_s, a_u = b["acc_sprung"].copy(), b["acc_unsprung"].copy()
    rng = np.random.default_rng(13)
    storm = (t >= NAN_STORM[0]) & (t < NAN_STORM[1])
    a_s[storm & (rng.random(t.size) < 0.6)] = np.nan
    a_u[storm & (rng.random(t.size) < 0.6)] = np.nan
    a_s[t >= BIAS_AT] += BIAS
    a_u[t >= BIAS_AT] += BIAS
    gap = b["gap"].copy()
    gap[np.flatnonzero(t >= DROPOUT[1])[0]] = 1.0
    keep = ~((t >= DROPOUT[0]) & (t < DROPOUT[1]))
    cols = {**{c: b[c] for c in b.columns}, "acc_sprung": a_s, "acc_unsprung": a_u, "gap": gap}
    return Batch(b.t_ns[keep], {c: v[keep] for c, v in cols.items()})


def window_error(out: Batch, d, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
    """(window starts, rms of the causal in-band error against the truth / rms of the in-band truth) on [t0, t1)."""
    t = out.t_ns / 1e9
    s = (t >= t0) & (t < t1)
    truth = np.interp(out.t_ns[s], d.t_ns, d.truth["elevation"])
    sos = butter(4, [0.33, 20.0], btype="band", fs=100.0, output="sos")
    e = sosfilt(sos, out["pasckf_elevation"][s] - truth)
    ref = np.sqrt(np.mean(sosfilt(sos, truth)[200:] ** 2))
    starts = np.arange(t0, t1 - 0.999, 1.0)
    rms = np.array([np.sqrt(np.mean(e[(t[s] >= a) & (t[s] < a + 1)] ** 2)) for a in starts])
    return starts, rms / ref


def settle_time(t: np.ndarray, ok: np.ndarray, t_fault_end: float) -> float:
    """Seconds from ``t_fault_end`` until ``ok`` holds for good (inf: never)."""
    if ok.all():
        return 0.0
    bad = np.flatnonzero(~ok)
    if bad[-1] + 1 >= ok.size:
        return float("inf")
    return max(0.0, float(t[bad[-1] + 1] - t_fault_end))


@pytest.fixture(scope="module")
def measured(drive):
    from roadstream.stages.pasckf import Pasckf

    d, nx = drive
    clean = run(Pasckf(None, context=ctx("pasckf")), nx)
    faulted = run(Pasckf(None, context=ctx("pasckf")), inject(nx))
    tf = faulted.t_ns / 1e9
    assert np.isfinite(faulted["pasckf_elevation"][:-1]).all()  # no NaN ever leaves the filter (flushed row aside)
    res: dict[str, dict[str, float]] = {}
    # each window ends 0.5 s before the next fault: the row before a dropout carries the estimate computed at
    # the first sample after it (the stage's measurement_delay), already re-initialised
    for name, end, nxt in (("nan_storm", NAN_STORM[1], DROPOUT[0] - 0.5), ("dropout", DROPOUT[1], BIAS_AT - 0.5),
                           ("bias_step", BIAS_AT, DURATION - 1.0)):
        s = (tf >= end) & (tf < nxt)
        t_flag = settle_time(tf[s], faulted["converged"][s] > 0.5, end)
        # the error windows start at the fault's end (the band-pass restarts there: a cut, for the dropout)
        w, err = window_error(faulted, d, end, nxt)
        _, err_clean = window_error(clean, d, end, nxt)
        t_err = settle_time(w + 1.0, err <= 1.5 * err_clean + 0.05, end)
        res[name] = {"flag_s": round(t_flag, 2), "error_s": round(t_err, 2),
                     "error_after": round(float(np.median(err[-10:])), 3),
                     "error_after_clean": round(float(np.median(err_clean[-10:])), 3)}
    res["identifications"] = {"clean": int(np.nansum(clean["id_event"])),
                              "faulted": int(np.nansum(faulted["id_event"]))}
    path = os.environ.get("RELIABILITY_JSON")
    if path:
        Path(path).write_text(json.dumps(res, indent=2))
    print(json.dumps(res))
    return res


def test_the_faults_are_seen_and_survived(measured):
    assert set(measured) >= {"nan_storm", "dropout", "bias_step"}


@pytest.mark.parametrize("fault", ["nan_storm", "dropout", "bias_step"])
def test_re_convergence_within_the_measured_bound(measured, fault):
    m, b = measured[fault], BOUNDS[fault]
    assert m["flag_s"] <= b["flag"], m
    assert m["error_s"] <= b["error"], m
    # re-converged means as good as without the fault: the last 10 s's error is the fault-free run's (+-50 %)
    assert m["error_after"] <= 1.5 * m["error_after_clean"] + 0.05, m
