"""The PASCKF stage identifies its car after identify_s and filters on with it: P4's IRI repaired,
the switch at one counted sample (chunking and resume do not matter), the nominal car left alone."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from graph_helpers import run_stage

from roadstream.analysis.iri import iri_segments
from roadstream.core.batch import Batch
from roadstream.core.stage import StageContext
from roadstream.scenarios import get_scenario, simulate
from roadstream.stages.pasckf import Pasckf, Sckf


@pytest.fixture(scope="module")
def p4():
    return simulate(get_scenario("P4"), seed=7, duration_s=60.0)  # truth: ms x 1.2, kt x 0.9


def _batch(d) -> Batch:
    n = d.t_ns.size
    return Batch(d.t_ns, {"acc_sprung": d.suspension["acc_sprung"], "acc_unsprung": d.suspension["acc_unsprung"],
                          "speed": d.truth["speed"], "gap": np.zeros(n), "narx_gq": np.full(n, 64e-6)})


def _stage(d, tmp_path, cls=Pasckf, state=None, **params):
    vp = tmp_path / "vehicle.yaml"
    vp.write_text(yaml.safe_dump(d.vehicle.to_dict()))
    st = cls({"sigma_acc": d.scenario.noise_sigma, **params}, resume_state=state,
             context=StageContext(stage_id="pasckf", vehicle_params_path=vp))
    st.open()
    return st


_run = run_stage


def _iri_error(d, est: np.ndarray, start_m: float) -> float:
    x = d.truth["distance"]
    keep = (x >= start_m) & np.isfinite(est)
    ref = np.array([v for _a, _b, v in iri_segments(x[keep], d.truth["elevation"][keep], segment_length=50.0)])
    got = np.array([v for _a, _b, v in iri_segments(x[keep], est[keep], segment_length=50.0)])
    return float(np.median(np.abs(got / ref - 1)))


def test_identified_car_repairs_the_iri_after_identify_s(p4, tmp_path):
    b = _batch(p4)
    st = _stage(p4, tmp_path, identify_s=30.0)  # P4's first 20 s are classes A and B: strokes too small
    on = _run(st, b)["pasckf_elevation"]
    off = _run(_stage(p4, tmp_path, identify_s=0.0), b)["pasckf_elevation"]
    assert st.identified is not None and st.identified.ok
    v, t = st.kp.sckf.vehicle, p4.truth_vehicle  # only ratios are identifiable (and all the filter needs)
    assert v.ks_l / v.ms == pytest.approx(t.ks_l / t.ms, rel=0.02)
    assert v.cs_l / v.ms == pytest.approx(t.cs_l / t.ms, rel=0.02)
    assert v.cs_a / v.ms == pytest.approx(t.cs_a / t.ms, rel=0.05)
    np.testing.assert_array_equal(on[:2999], off[:2999])  # the file's car until the switch (one sample of delay)
    start = float(p4.truth["distance"][4000])  # 10 s after the switch
    e_on, e_off = _iri_error(p4, on, start), _iri_error(p4, off, start)
    assert e_on < 0.06 and e_off > 2 * e_on, (e_on, e_off)


def test_the_switch_is_chunk_and_resume_invariant(p4, tmp_path):
    b = _batch(p4).slice(0, 2600)
    one = _run(_stage(p4, tmp_path, identify_s=12.0), b)
    many = _run(_stage(p4, tmp_path, identify_s=12.0), b, [1, 1198, 3, 1, 997, 400])
    np.testing.assert_array_equal(one["pasckf_elevation"], many["pasckf_elevation"])
    first = _stage(p4, tmp_path, identify_s=12.0)
    head = first.process({"in": b.slice(0, 700)}).get("out")
    second = _stage(p4, tmp_path, Pasckf, first.snapshot(), identify_s=12.0)
    rest = _run(second, b.slice(700, len(b)))
    np.testing.assert_array_equal(Batch.concat([head, rest])["pasckf_elevation"], one["pasckf_elevation"])


def test_nominal_car_and_the_sckf_baseline_are_left_alone(tmp_path):
    d = simulate(get_scenario("P1"), seed=11, duration_s=25.0)
    st = _stage(d, tmp_path, identify_s=20.0)
    _run(st, _batch(d))
    assert st.identified is not None and st.identified.ok
    for k in ("ks/ms", "cs/ms"):
        assert st.identified.ratios[k] == pytest.approx(1.0, abs=0.015), k
    sc = _stage(d, tmp_path, Sckf, identify_s=20.0, class_source="fixed")
    _run(sc, _batch(d))
    assert sc.identified is None  # the paper's constant-everything baseline
