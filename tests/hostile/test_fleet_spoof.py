"""Aggregator: one (spoofed) vehicle id cannot dominate a map segment nor flood the map with new segments."""

from __future__ import annotations

import random

from hostile import fleet_helpers as H  # package-qualified: tests/fleet has a fleet_helpers.py too
from roadstream.fleet.aggregator import Aggregator, PassLimits
from roadstream.fleet.store import MapStore

DAY = 86_400 * 10**9


def legit(agg: Aggregator, vehicles: int, passes: int = 2) -> None:
    rng = random.Random(1)
    for v in range(vehicles):
        for k in range(passes):
            agg.ingest(f"car{v}", (v * passes + k) * 10**9,
                       H.segment(48.0, 11.0, iri=2.0 * (1 + rng.gauss(0, 0.02)), sigma=0.1, cls="B", conf=0.8,
                                 speed_mean=10.0 + k))


def attack(agg: Aggregator, n: int = 300, spread_days: bool = False, vehicle: str = "evil") -> None:
    for i in range(n):
        t = (i + 1) * DAY if spread_days else 10**12 + i
        agg.ingest(vehicle, t, H.segment(48.0, 11.0, iri=24.9, sigma=0.01, cls="H", conf=0.99, gq_n0=0.5,
                                         speed_mean=float(i)))


def test_300_passes_of_one_id_do_not_move_the_cell():
    """Before: 300 passes of one id moved the cell from IRI 2.0 / class B to 24.9 / H."""
    for vehicles in (2, 4, 10):
        agg = Aggregator()
        legit(agg, vehicles)
        (cell,) = agg.cells.values()
        before = cell.iri
        attack(agg)
        assert cell.passes == 2 * vehicles + 300
        assert abs(cell.iri / before - 1) < 0.01 and cell.road_class == "B", (vehicles, cell.iri, cell.road_class)
        assert cell.trimmed == 1 and agg.stats()["outliers"] == 1


def test_spoofed_timestamps_over_300_days_do_not_help():
    """A window per day caps one vehicle at a pass a day, and its windows at vehicle_max_windows; the outlier
    vehicle is left out across vehicles whatever its weight."""
    agg = Aggregator()
    legit(agg, 3)
    (cell,) = agg.cells.values()
    attack(agg, spread_days=True)
    assert abs(cell.iri / 2.0 - 1) < 0.05 and cell.road_class == "B" and cell.trimmed == 1
    vc = cell.contribs["evil"]
    assert vc.m + 1 == 300 and vc.effective(agg.params.vehicle_max_windows)[0][0] <= 10 * vc.cur[0] / vc.n + 1e-9


def test_one_vehicle_alone_or_with_one_other_weighs_one_pass_per_window():
    agg = Aggregator()
    for i in range(50):
        agg.ingest("chatty", 10**9 + i, H.segment(48.0, 11.0, iri=3.0, sigma=0.1, speed_mean=float(i)))
    agg.ingest("quiet", 2 * 10**9, H.segment(48.0, 11.0, iri=2.0, sigma=0.1))
    (cell,) = agg.cells.values()
    assert cell.passes == 51 and abs(cell.iri - 2.5) < 1e-9  # the two vehicles weigh the same
    assert cell.trimmed == 0


def test_junk_new_cells_of_one_id_are_capped_and_counted():
    """Before: 100 000 junk passes made 85 000 junk map segments."""
    agg = Aggregator()
    rng = random.Random(3)
    n = 20_000
    for i in range(n):
        agg.ingest("junk", 10**12 + i, H.segment(rng.uniform(-80, 80), rng.uniform(-170, 170), iri=rng.uniform(1, 9)))
    cap = PassLimits().max_new_cells_per_vehicle
    assert len(agg.cells) == cap and agg.stats()["rejected_by"] == {"new_cells_vehicle": n - cap}
    agg.ingest("car1", 10**12, H.segment(10.0, 10.0))  # another vehicle still creates segments
    assert len(agg.cells) == cap + 1


def test_many_ids_are_capped_in_all(tmp_path):
    """Junk from many ids is capped by the total per window (arrival clock: spoofed pass times do not help)."""
    rng = random.Random(4)
    limits = PassLimits(max_new_cells_total=300, max_new_cells_per_vehicle=50)
    with MapStore(tmp_path / "m.sqlite", limits=limits, clock=lambda: 10**18) as st:
        items = [(f"fake{i}", i * 10**13, H.segment(rng.uniform(-80, 80), rng.uniform(-170, 170)))
                 for i in range(2000)]
        st.ingest(items)
        s = st.stats()
        assert s["cells"] == 300 and s["rejected_by"] == {"new_cells_total": 1700}
    with MapStore(tmp_path / "m.sqlite", limits=limits, clock=lambda: 10**18 + 3600 * 10**9) as st:  # an hour on
        st.ingest([("fake0", 1, H.segment(1.0, 1.0))])
        assert st.stats()["cells"] == 301
