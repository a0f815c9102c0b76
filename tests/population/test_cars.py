"""The car population (tools/population/cars.py): ranges, determinism, vehicle.yaml keys, seed ranges."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from tools.population.cars import (
    HELDOUT_BASE,
    NOMINAL,
    RANGES,
    SEED_SETS,
    SHARED_EVAL_BASE,
    VEHICLE_KEYS,
    car_params,
    check_evaluation_seed,
    population,
)

REPO = Path(__file__).resolve().parents[2]


def test_keys_are_those_of_the_vehicle_file_and_nominal_is_the_file() -> None:
    file = yaml.safe_load((REPO / "config" / "vehicle.yaml").read_text())
    assert set(car_params(SHARED_EVAL_BASE)) == set(VEHICLE_KEYS) == set(NOMINAL)
    assert set(VEHICLE_KEYS) <= set(file)  # the file may hold more (measured curves)
    assert {k: float(file[k]) for k in VEHICLE_KEYS if k != "cs_a"} == {k: v for k, v in NOMINAL.items() if k != "cs_a"}
    assert abs(float(file["cs_a"])) == NOMINAL["cs_a"]  # Table 2's 1000 N s/m, in either sign convention


def test_population_respects_its_ranges_and_fills_them() -> None:
    cars = [car_params(s) for s in range(SHARED_EVAL_BASE, SHARED_EVAL_BASE + 400)]
    for k, (lo, hi, _unit) in RANGES.items():
        vals = np.array([c[k] / c["cs_l"] if k == "cs_a" else c[k] for c in cars])
        assert vals.min() >= lo and vals.max() <= hi, k
        # uniform: the sample spans the range (400 draws leave < 1 % at each end with probability ~0.98)
        assert vals.min() < lo + 0.02 * (hi - lo) and vals.max() > hi - 0.02 * (hi - lo), k
    signs = np.sign([c["cs_a"] for c in cars])
    assert (signs > 0).mean() == pytest.approx(0.5, abs=0.1)
    assert all(abs(c["cs_a"]) < c["cs_l"] for c in cars)  # both damping rates positive


def test_deterministic_and_different_per_seed() -> None:
    assert car_params(900007) == car_params(900007)
    assert car_params(900007) != car_params(900008)
    assert [c.params for c in population(3)] == [car_params(s) for s in (900000, 900001, 900002)]
    assert car_params(12) == car_params(12)  # training seeds work for training on roadstream's simulator


def test_seed_sets_are_disjoint_and_training_seeds_are_refused() -> None:
    sets = list(SEED_SETS.values())
    for i, a in enumerate(sets):
        for b in sets[i + 1:]:
            assert not set(a) & set(b)
    assert HELDOUT_BASE in SEED_SETS["heldout"] and SHARED_EVAL_BASE in SEED_SETS["shared_eval"]
    with pytest.raises(ValueError, match="training"):
        check_evaluation_seed(99_999)
    with pytest.raises(ValueError):
        population(5, seed_base=99_998)
    check_evaluation_seed(100_000)
