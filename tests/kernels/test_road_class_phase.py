"""The road-class fit phase: fits move by the phase, chunking does not matter (fleet-ingest staggers vehicles by it)."""

import numpy as np

from roadstream.kernels.road_class import RoadClassParams, road_class_init_state, road_class_run
from roadstream.scenarios import get_scenario, simulate


def _run(p: RoadClassParams, y: np.ndarray, v: np.ndarray, chunks: list[int]):
    st = road_class_init_state(p)
    outs, i = [], 0
    for k in chunks:
        st, o = road_class_run(p, st, y[i:i + k], v[i:i + k])
        outs.append(o.gd_fit)
        i += k
    return np.concatenate(outs)


def test_phase_moves_the_fit_instants_and_chunking_does_not_matter() -> None:
    d = simulate(get_scenario("P2"), seed=4, duration_s=30.0)
    y, v = d.truth["elevation"], d.truth["speed"]
    n = y.size
    for phase in (0, 37):
        p = RoadClassParams(phase=phase)
        one = _run(p, y, v, [n])
        many = _run(p, y, v, [1, 99, 37, 500, 1263, n - 1900])
        np.testing.assert_array_equal(one, many)
        a, b = one[:-1], one[1:]
        changes = np.flatnonzero(~((a == b) | (np.isnan(a) & np.isnan(b)))) + 1  # first sample of a new fit value
        assert changes.size > 5
        assert np.all((changes + phase) % 100 == 99), (phase, changes[:5])
