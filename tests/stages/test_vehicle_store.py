"""The vehicle_store sink keeps the car identified online as a vehicle file, and a graph's
vehicle.start_from starts the next run on it (falling back to vehicle.params when it is missing or bad)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
import yaml

from roadstream.core.batch import Batch
from roadstream.core.graph import parse_graph
from roadstream.core.stage import StageContext, StageError
from roadstream.physics.vehicle import VehicleParams
from roadstream.scenarios import get_scenario, simulate
from roadstream.stages.pasckf import Pasckf
from roadstream.stages.vehicle_store import VehicleStore, car_from_row


def _store(tmp_path: Path, vehicle: Path) -> VehicleStore:
    st = VehicleStore({"path": "store/car.yaml"}, context=StageContext(stage_id="store", vehicle_params_path=vehicle,
                                                                       base_dir=tmp_path))
    st.open()
    return st


def test_the_car_the_pasckf_stage_identified_is_stored_and_reads_back(tmp_path: Path) -> None:
    d = simulate(get_scenario("P4"), seed=7, duration_s=45.0)  # truth: ms x 1.2, kt x 0.9 of the file's car
    vp = tmp_path / "vehicle.yaml"
    vp.write_text(yaml.safe_dump(d.vehicle.to_dict()))
    n = d.t_ns.size
    batch = Batch(d.t_ns, {"acc_sprung": d.suspension["acc_sprung"], "acc_unsprung": d.suspension["acc_unsprung"],
                           "speed": d.truth["speed"], "gap": np.zeros(n), "narx_gq": np.full(n, 64e-6)})
    pk = Pasckf({"sigma_acc": d.scenario.noise_sigma, "identify_s": 30.0, "identify_apply_delay_s": 0.0},
                context=StageContext(stage_id="pasckf", vehicle_params_path=vp))
    pk.open()
    out = pk.process({"in": batch})["out"]
    pk.close()
    assert np.count_nonzero(out["id_event"]) == 1, "one identified car taken into use"
    st = _store(tmp_path, vp)
    for lo in range(0, len(out), 700):  # in chunks: the file holds the latest car whatever the chunking
        st.process({"in": out.slice(lo, min(lo + 700, len(out)))})
    st.close()
    stored = VehicleParams.from_yaml(tmp_path / "store" / "car.yaml")
    used = pk.in_use.vehicle
    for k in ("ms", "mu", "kt", "ks_l", "ks_n", "cs_l", "cs_a", "cs_n"):
        assert getattr(stored, k) == pytest.approx(getattr(used, k), rel=1e-12), k
    # the identified car, not the file's: ks/ms of the heavier truth car (x 1/1.2)
    assert stored.ks_l / stored.ms == pytest.approx(d.vehicle.ks_l / d.vehicle.ms / 1.2, rel=0.05)
    assert st.writes == 1


def test_rows_without_an_event_or_with_bad_values_store_nothing(tmp_path: Path, caplog) -> None:
    vp = tmp_path / "vehicle.yaml"
    vp.write_text(yaml.safe_dump(VehicleParams().to_dict()))
    st = _store(tmp_path, vp)
    b = VehicleStore.example_input()["in"]
    st.process({"in": Batch(b.t_ns, {**b.data, "id_event": np.zeros(len(b))})})
    bad = dict(b.data)
    bad["id_ms_mu"] = np.full(len(b), np.nan)
    with caplog.at_level(logging.WARNING):
        st.process({"in": Batch(b.t_ns, bad)})
    assert "not stored" in caplog.text
    assert not (tmp_path / "store" / "car.yaml").exists()
    with pytest.raises(StageError, match="lacks"):
        st.process({"in": Batch(b.t_ns, {"id_event": b["id_event"]})})
    st.process({"in": b})
    assert VehicleParams.from_yaml(tmp_path / "store" / "car.yaml") == car_from_row(
        VehicleParams(), {c: float(b[c][1]) for c in b.columns})


def _graph(tmp_path: Path) -> dict:
    return {"version": 1, "vehicle": {"params": "vehicle.yaml", "start_from": "store/car.yaml"},
            "stages": [{"id": "src", "plugin": "testing.counter", "params": {"n": 3}}]}


def test_start_from_is_used_when_valid_and_params_otherwise(tmp_path: Path, caplog) -> None:
    (tmp_path / "vehicle.yaml").write_text(yaml.safe_dump(VehicleParams().to_dict()))
    spec = parse_graph(_graph(tmp_path), tmp_path)
    assert spec.vehicle_params == (tmp_path / "vehicle.yaml").resolve()  # first drive: nothing stored yet
    assert spec.vehicle_start_from == (tmp_path / "store" / "car.yaml").resolve()
    (tmp_path / "store").mkdir()
    (tmp_path / "store" / "car.yaml").write_text(yaml.safe_dump(VehicleParams().scaled(ms=1.3).to_dict()))
    assert parse_graph(_graph(tmp_path), tmp_path).vehicle_params == (tmp_path / "store" / "car.yaml").resolve()
    (tmp_path / "store" / "car.yaml").write_text("ms: -3\n")  # a damaged store never stops the run
    with caplog.at_level(logging.WARNING, logger="roadstream.graph"):
        spec = parse_graph(_graph(tmp_path), tmp_path)
    assert spec.vehicle_params == (tmp_path / "vehicle.yaml").resolve()
    assert "not a usable vehicle file" in caplog.text


def test_the_runtime_tells_stages_when_they_start_on_a_stored_car(tmp_path: Path) -> None:
    from roadstream.core.graph import compile_graph
    from roadstream.core.runtime import Runtime

    (tmp_path / "vehicle.yaml").write_text(yaml.safe_dump(VehicleParams().to_dict()))
    rt = Runtime(compile_graph(parse_graph(_graph(tmp_path), tmp_path)), warmup=False)
    assert rt.make_context("src").vehicle_identified is False  # nothing stored: the generic file
    (tmp_path / "store").mkdir()
    (tmp_path / "store" / "car.yaml").write_text(yaml.safe_dump(VehicleParams().scaled(ms=1.3).to_dict()))
    rt = Runtime(compile_graph(parse_graph(_graph(tmp_path), tmp_path)), warmup=False)
    ctx = rt.make_context("src")
    assert ctx.vehicle_identified is True and ctx.vehicle_params_path == (tmp_path / "store" / "car.yaml").resolve()
