import numpy as np
import pytest

from roadstream.analysis.iso8608 import fit_gd_n0
from roadstream.physics.road import ISO_CLASSES, RoadError, generate_route, parse_route


@pytest.mark.parametrize("method", ["ou", "harmonic"])
@pytest.mark.parametrize("road_class", list("ABCDE"))
def test_generated_road_matches_its_class(method: str, road_class: str) -> None:
    road = generate_route([(road_class, 1000.0)], seed=11, method=method)
    fit = fit_gd_n0(road.elevation, road.dx)
    assert fit.gd_n0 == pytest.approx(ISO_CLASSES[road_class], rel=0.25)
    assert fit.road_class == road_class


def test_literal_eq1_would_be_twice_as_rough() -> None:
    # guard against the known trap: the generator's level is the one-sided Gd, not 2 x Gd
    fits = [fit_gd_n0(generate_route([("C", 1000.0)], seed=s).elevation, 0.05).gd_n0 for s in range(6)]
    ratio = np.mean(fits) / ISO_CLASSES["C"]
    assert 0.85 < ratio < 1.15


@pytest.mark.parametrize("method", ["ou", "harmonic"])
def test_no_elevation_step_at_class_changes(method: str) -> None:
    road = generate_route("A:100,E:100,A:100,C:100", seed=2, method=method)
    steps = np.abs(np.diff(road.elevation))
    rms_step_e = np.sqrt(np.mean(steps[(road.distance[1:] > 110) & (road.distance[1:] < 190)] ** 2))
    for boundary in (100.0, 200.0, 300.0):
        i = int(round(boundary / road.dx))
        near = steps[i - 5:i + 5]
        # a step at the boundary would be of the order of the E road's elevation, ~0.1 m
        assert near.max() < 4 * rms_step_e


def test_road_is_reproducible_and_seeded() -> None:
    a = generate_route("B:200", seed=5)
    b = generate_route("B:200", seed=5)
    c = generate_route("B:200", seed=6)
    assert np.array_equal(a.elevation, b.elevation)
    assert not np.array_equal(a.elevation, c.elevation)


def test_speed_change_leaves_the_road_unchanged() -> None:
    from roadstream.scenarios import custom_scenario, simulate

    road = generate_route("C:200", seed=4)
    for kmh in (20.0, 70.0):
        drive = simulate(custom_scenario("C:200", speed_kmh=kmh), seed=4)
        # the road under the tyre is the same function of distance at any speed
        assert np.allclose(drive.truth["elevation"], road.at(drive.truth["distance"]), rtol=0, atol=1e-12)
        assert drive.truth["distance"][-1] == pytest.approx(200.0, abs=kmh / 3.6 / 100)


def test_route_errors_name_the_value() -> None:
    with pytest.raises(RoadError, match="'Q'"):
        parse_route("Q:100")
    with pytest.raises(RoadError, match="-3"):
        parse_route("A:-3")
    with pytest.raises(RoadError, match="CLASS:LENGTH"):
        parse_route("A100")
    with pytest.raises(RoadError, match="method"):
        generate_route("A:10", method="euler")


def test_class_accepts_any_gd_n0() -> None:
    road = generate_route([(100e-6, 1000.0)], seed=3)
    assert fit_gd_n0(road.elevation, road.dx).gd_n0 == pytest.approx(100e-6, rel=0.25)
