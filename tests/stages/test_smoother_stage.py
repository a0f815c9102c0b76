"""The smoother stage: the sliding-window RTS smoother equals the whole-record one when the window holds the
record, comes within ~0.002 of it at the default 20 s lag, and does not depend on batching."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from graph_helpers import run_stage

from roadstream.core.batch import Batch
from roadstream.core.stage import StageContext
from roadstream.evaluation import score, smooth
from roadstream.scenarios import get_scenario, simulate
from roadstream.stages.smoother import Smoother


@pytest.fixture(scope="module")
def drive():
    return simulate(get_scenario("P1"), seed=7, duration_s=45.0)


def _stage(drive, tmp_path, **params) -> Smoother:
    vp = tmp_path / "vehicle.yaml"
    vp.write_text(yaml.safe_dump(drive.vehicle.to_dict()))
    st = Smoother({"sigma_acc": drive.scenario.noise_sigma, "bias": "none", "class_source": "fixed", **params},
                  context=StageContext(stage_id="smooth", vehicle_params_path=vp))
    st.open()
    return st


def _batch(d) -> Batch:
    n = d.t_ns.size
    return Batch(d.t_ns, {"acc_sprung": d.suspension["acc_sprung"], "acc_unsprung": d.suspension["acc_unsprung"],
                          "speed": d.truth["speed"], "gap": np.zeros(n)})


_run = run_stage


def test_a_window_holding_the_record_is_the_whole_record_smoother(drive, tmp_path):
    out = _run(_stage(drive, tmp_path, lag_s=600.0, identify_s=0.0), _batch(drive))
    assert len(out) == drive.t_ns.size and np.array_equal(out.t_ns, drive.t_ns)
    ref = smooth(drive)  # NaN for the last sample, whose measurement never comes; the stage predicts it
    # (the predicted last row adds nothing but rounding to the backward pass)
    assert np.max(np.abs(out["smoother_elevation"][:-1] - ref[:-1])) < 1e-12
    assert np.isfinite(out["smoother_elevation"][-1])


def test_the_default_lag_is_within_a_hair_of_the_whole_record(drive, tmp_path):
    out = _run(_stage(drive, tmp_path, identify_s=0.0), _batch(drive))
    r2_window = score(drive, out["smoother_elevation"])["M2"]["r2"]
    r2_whole = score(drive, smooth(drive))["M2"]["r2"]
    assert r2_whole > 0.99 and abs(r2_window - r2_whole) < 0.002, (r2_window, r2_whole)


def test_chunked_equals_one_pass_bit_for_bit(drive, tmp_path):
    b = _batch(drive)
    one = _run(_stage(drive, tmp_path, lag_s=3.0, block_s=2.0), b)
    sizes = [1, 7, 250, 999, 1] + [333] * 3
    sizes.append(len(b) - sum(sizes))
    many = _run(_stage(drive, tmp_path, lag_s=3.0, block_s=2.0), b, sizes)
    assert np.array_equal(one.t_ns, many.t_ns)
    for c in ("smoother_elevation", "smoother_sigma"):
        assert np.array_equal(one[c], many[c], equal_nan=True)


def test_hostile_input_gives_no_nan(drive, tmp_path):
    b = _batch(drive)
    acc = np.array(b["acc_unsprung"])
    acc[1000:1010] = np.nan
    acc[2000:2005] = 50.0  # saturated
    acc[2500:2600] = 0.0
    bad = Batch(b.t_ns, {**{c: b[c] for c in b.columns}, "acc_unsprung": acc})
    out = _run(_stage(drive, tmp_path, lag_s=2.0, block_s=2.0), bad, [700] * (len(bad) // 700) + [len(bad) % 700])
    assert len(out) == len(bad) and np.all(np.isfinite(out["smoother_elevation"]))


@pytest.fixture(scope="module")
def p4():
    return simulate(get_scenario("P4"), seed=7, duration_s=40.0)  # truth: ms x 1.2, kt x 0.9


def test_the_identified_car_repairs_p4(p4, tmp_path):
    b = _batch(p4)
    r2 = {}
    for label, ident in (("file", 0.0), ("identified", 30.0)):
        st = _stage(p4, tmp_path, identify_s=ident)
        out = _run(st, b)
        assert np.array_equal(out.t_ns, p4.t_ns)
        r2[label] = score(p4, out["smoother_elevation"])["M2"]["r2"]
    assert st.identified is not None and st.identified.ok
    # only ratios are identifiable (hold mu keeps the file's ms/mu where the tyre fit cannot tell it apart)
    assert st.identified.ratios["ks/ms"] == pytest.approx(1 / 1.2, rel=0.02)
    assert st.identified.ratios["cs/ms"] == pytest.approx(1 / 1.2, rel=0.02)
    assert r2["identified"] > 0.99 > r2["file"] + 0.01


def test_identification_is_chunk_and_resume_invariant(p4, tmp_path):
    b = _batch(p4)
    one = _run(_stage(p4, tmp_path, identify_s=12.0, lag_s=3.0, block_s=2.0), b)
    many = _run(_stage(p4, tmp_path, identify_s=12.0, lag_s=3.0, block_s=2.0), b, [1, 1199, 3, 997, len(b) - 2200])
    np.testing.assert_array_equal(one["smoother_elevation"], many["smoother_elevation"])
    first = _stage(p4, tmp_path, identify_s=12.0, lag_s=3.0, block_s=2.0)
    head = first.process({"in": b.slice(0, 700)}).get("out")  # still holding: nothing out yet
    assert head is None
    vp = tmp_path / "vehicle.yaml"
    second = Smoother({"sigma_acc": p4.scenario.noise_sigma, "bias": "none", "class_source": "fixed",
                       "identify_s": 12.0, "lag_s": 3.0, "block_s": 2.0}, resume_state=first.snapshot(),
                      context=StageContext(stage_id="smooth", vehicle_params_path=vp))
    second.open()
    rest = _run(second, b.slice(700, len(b)))
    np.testing.assert_array_equal(rest["smoother_elevation"], one["smoother_elevation"])
