"""The narx stage's complementary inverse opens from the first sample when the run starts on a stored car
(StageContext.vehicle_identified: the graph's vehicle.start_from was used), and not on the generic file."""

from __future__ import annotations

import numpy as np
import yaml

from roadstream.core.batch import Batch
from roadstream.core.stage import StageContext
from roadstream.physics.vehicle import VehicleParams
from roadstream.scenarios import get_scenario, simulate
from roadstream.stages.narx import Narx


def _inverse(tmp_path, identified: bool, filled: np.ndarray) -> np.ndarray:
    d = simulate(get_scenario("P2"), seed=5, duration_s=12.0)
    n = d.t_ns.size
    vp = tmp_path / "car.yaml"
    vp.write_text(yaml.safe_dump(VehicleParams().to_dict()))
    st = Narx({"identify_s": 30.0}, context=StageContext(stage_id="narx", vehicle_params_path=vp,
                                                          vehicle_identified=identified))
    st.open()
    a_u = d.suspension["acc_unsprung"].copy()
    a_u[filled > 0] = 0.5 * (a_u[np.flatnonzero(filled > 0) - 1] + a_u[np.flatnonzero(filled > 0) + 1])
    out = st.process({"in": Batch(d.t_ns, {"acc_sprung": d.suspension["acc_sprung"], "acc_unsprung": a_u,
                                            "speed": d.truth["speed"], "distance": d.truth["distance"],
                                            "gap": np.zeros(n), "filled": filled})})["out"]
    st.close()
    return np.asarray(out["inverse_elevation"], float)


def test_the_blend_opens_on_a_stored_car_only(tmp_path) -> None:
    n = 1201
    filled = np.zeros(n)
    filled[np.arange(300, 1100, 37)] = 2.0  # acc_unsprung interpolated across one-sample gaps
    clean = np.zeros(n)
    generic = _inverse(tmp_path, False, filled)
    stored = _inverse(tmp_path, True, filled)
    assert np.array_equal(generic, _inverse(tmp_path, False, filled))  # deterministic
    assert not np.allclose(generic[400:], stored[400:])  # the stored car opens the mode at the first fill
    assert np.array_equal(generic[:300], stored[:300])  # and nothing changes before it
    assert np.array_equal(_inverse(tmp_path, True, clean), _inverse(tmp_path, False, clean))  # clean: identical
